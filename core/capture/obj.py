"""Fast reader of plain Wavefront OBJ triangle files (the mesh-sequence captures' format).

trimesh's OBJ loader builds Python objects per line and handles materials, texture coordinates
and groups; a capture frame of 10k vertices takes it about 0.1 s. Capture frames are almost
always plain ``v x y z`` and ``f a b c`` lines (the five real captures of the benchmark all
are), and numpy parses those from the bytes directly: :func:`read_obj` reads such files and
returns None for anything else (statements other than ``v``, ``f`` and ones a surface ignores,
negative indices, polygons, ragged vertex lines), so the caller falls back to trimesh, which
stays the reference reader.

Numbers come out exactly as ``float()`` gives them: a decimal ``[-]digits[.digits]`` of at most
15 significant digits is an exact integer over an exact power of ten (at most 10**22), so one
division rounds it correctly (Clinger's fast path); other numbers (exponents, 17-digit
exports) go through ``float()`` itself, or numpy's correctly rounded text parser when they are
many.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["read_obj", "parse_numbers"]

_POW10F = 10.0 ** np.arange(23)
_POW10I = 10 ** np.arange(16, dtype=np.int64)
#: Above this share of tokens needing ``float()``, ``float()`` parses all of them.
_SLOW_SHARE = 0.05
_SPACE, _NL, _DOT, _MINUS, _SLASH = 32, 10, 46, 45, 47
#: Statements a closed triangle surface does without.
_IGNORED = {b"vn", b"vt", b"vp", b"o", b"g", b"s", b"usemtl", b"mtllib"}


def parse_numbers(buf: np.ndarray):
    """Decimal numbers in a byte array, separated by bytes <= 32, as float64.

    Returns None when a token is not a number.
    """
    char = buf > _SPACE
    starts = char & ~np.r_[False, char[:-1]]
    begin = np.flatnonzero(starts)
    end = np.flatnonzero(char & ~np.r_[char[1:], False]) + 1
    n = len(begin)
    if n == 0:
        return np.zeros(0)
    digit = buf - np.uint8(48)
    is_digit = digit < 10
    dots = np.flatnonzero(buf == _DOT)
    minus = np.flatnonzero(buf == _MINUS)
    other = np.flatnonzero(char & ~is_digit & (buf != _DOT) & (buf != _MINUS))
    token = np.cumsum(starts, dtype=np.int32) - 1  # token of every byte

    def tok_of(p):
        return token[p]

    slow = np.zeros(n, dtype=bool)
    slow[tok_of(other)] = True
    dtok = tok_of(dots)
    dot_at = np.full(n, -1, dtype=np.int64)
    dot_at[dtok] = dots
    slow[dtok[np.bincount(dtok, minlength=n)[dtok] > 1]] = True
    mtok = tok_of(minus)
    slow[mtok[minus != begin[mtok]]] = True
    neg = np.zeros(n, dtype=bool)
    neg[mtok] = True
    length = end - begin
    n_digits = length - (dot_at >= 0) - neg
    slow |= (n_digits <= 0) | (n_digits > 15)
    if slow.mean() > _SLOW_SHARE:
        # numpy's own text parser (correctly rounded, as float() is); it stops at the first
        # token it cannot read (and warns about it), which the count then shows.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            values = np.fromstring(buf.tobytes(), dtype=np.float64, sep=" ")
        return values if len(values) == n else None
    dpos = np.flatnonzero(is_digit)
    tok = tok_of(dpos)
    dot = dot_at[tok]
    # Place value of a digit: the digits after it in its token.
    place = np.minimum(end[tok] - 1 - dpos - (dot > dpos), 15)
    m = np.bincount(tok, weights=digit[dpos] * _POW10I[place], minlength=n)
    n_frac = np.where(dot_at >= 0, end - 1 - dot_at, 0)
    value = m / _POW10F[np.minimum(n_frac, 22)]
    value[neg] = -value[neg]
    for i in np.flatnonzero(slow):
        try:
            value[i] = float(buf[begin[i]:end[i]].tobytes())
        except ValueError:
            return None
    return value


def _lines_of(body, start, length, chosen):
    """The bytes of the chosen lines, others blanked, over the span from the first to the last
    chosen line (a capture's ``v`` and ``f`` lines come in two blocks)."""
    idx = np.flatnonzero(chosen)
    if len(idx) == 0:
        return np.zeros(0, dtype=np.uint8)
    lo, hi = start[idx[0]], start[idx[-1]] + length[idx[-1]]
    span = body[lo:hi]
    if len(idx) == idx[-1] - idx[0] + 1:
        return span
    keep = np.repeat(chosen[idx[0]:idx[-1] + 1], length[idx[0]:idx[-1] + 1])
    return np.where(keep, span, np.uint8(_SPACE))


def read_obj(path: str):
    """(vertices, faces) of a plain OBJ triangle file, or None when it is not plain.

    Parameters
    ----------
    path : str

    Returns
    -------
    (V, 3) float64 array and (F, 3) int64 array of 0-based indices, or None.

    Raises
    ------
    OSError
        The file cannot be read.
    """
    with open(path, "rb") as fh:
        data = fh.read()
    buf = np.frombuffer(data, dtype=np.uint8)
    if len(buf) < 4:
        return None
    newline = buf == _NL
    start = np.r_[0, np.flatnonzero(newline[:-1]) + 1]
    lead = buf[start]
    second = buf[np.minimum(start + 1, len(buf) - 1)]
    is_v = (lead == ord("v")) & (second == _SPACE)
    is_f = (lead == ord("f")) & (second == _SPACE)
    blank = lead <= _SPACE
    other = np.flatnonzero(~(is_v | is_f | blank))
    for i in other:
        # Statements a surface can ignore (comments, normals, texture coordinates, groups,
        # materials); anything else is not a plain triangle file.
        word = data[start[i]:start[i] + 8].split(None, 1)[0]
        if not (word.startswith(b"#") or word in _IGNORED):
            return None
    length = np.diff(np.r_[start, len(buf)])
    body = buf.copy()
    body[start] = _SPACE  # the statement letters
    verts = parse_numbers(_lines_of(body, start, length, is_v))
    fbuf = _lines_of(body, start, length, is_f)
    slash = fbuf == _SLASH
    if slash.any():
        # v/vt/vn corners: only the vertex index counts; blank the rest of each corner.
        char = fbuf > _SPACE
        token = np.cumsum(char & ~np.r_[False, char[:-1]])
        last = np.maximum.accumulate(np.where(slash, token, 0))
        fbuf = np.where(char & (last == token), np.uint8(_SPACE), fbuf)
    if np.any((fbuf == _DOT) | (fbuf == _MINUS)):
        return None  # relative or non-integer indices
    # Indices are plain integers: numpy's integer text parser (it stops at the first token
    # that is not one, which the counts below then show).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        faces = np.fromstring(fbuf.tobytes(), dtype=np.int64, sep=" ")
    nv, nf = int(is_v.sum()), int(is_f.sum())
    if verts is None or faces is None or nv == 0 or nf == 0:
        return None
    if verts.size != 3 * nv or faces.size != 3 * nf:
        return None  # w coordinates, vertex colours, slashes or polygons
    idx = faces.astype(np.int64)
    if idx.min() < 1 or idx.max() > nv:
        return None
    return verts.reshape(-1, 3), idx.reshape(-1, 3) - 1
