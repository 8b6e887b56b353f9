"""Interrupted runs lose nothing (issue 15): SIGTERM and Ctrl-C in batch leave no output, no
traceback and no worker process; the --cache stays valid (a killed writer leaves no entry that a
later run reads; unreadable entries are computed again; stale temporary files are removed)."""

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import batch
from bad_inputs import boxes

ROOT = Path(batch.__file__).resolve().parent


def _children(pid: int) -> list:
    """Process ids whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _entries_valid(cache: Path) -> int:
    """Every entry of the cache unpickles whole; no temporary file is left. Returns the count."""
    batch.package()  # batch's entries hold ``reebrig.core`` objects
    assert not list(cache.glob("*.tmp"))
    entries = list(cache.glob("*.pkl"))
    for path in entries:
        with open(path, "rb") as fh:
            pickle.load(fh)
    return len(entries)


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT"])
def test_signal_mid_run_leaves_nothing(how, tmp_path):
    """The signal arrives while the worker processes analyse frames (Ctrl-C as a terminal sends
    it: to the whole process group)."""
    seq = boxes(tmp_path / "seq", 16)
    out, cache = tmp_path / "out", tmp_path / "cache"
    out.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "batch.py", "--meshes", str(seq), "--json", str(out / "r.json"),
         "--bvh", str(out / "r.bvh"), "--jobs", "2", "--cache", str(cache), "--progress",
         "json"], cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        start_new_session=True)
    lines = []
    try:
        for line in proc.stderr:  # wait for the first finished frame (the first shape line,
            lines.append(line)    # done 0, only names the up axis)
            if '"stage": "shape"' in line and json.loads(line)["done"] >= 1:
                break
        workers = _children(proc.pid)
        assert workers, "the per-frame stage runs in worker processes"
        if how == "SIGTERM":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        t0 = time.monotonic()
        _, rest = proc.communicate(timeout=30)
        assert time.monotonic() - t0 < 30
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr = "".join(lines) + rest
    assert proc.returncode == 1, stderr[-2000:]
    assert "Traceback" not in stderr
    last = stderr.strip().splitlines()[-1]
    word = "terminated (SIGTERM)" if how == "SIGTERM" else "interrupted"
    assert last == f"batch.py: {word}: no output written"
    assert list(out.iterdir()) == []
    deadline = time.monotonic() + 10
    while any(map(_alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(map(_alive, workers)), "worker processes outlived the run"
    assert 1 <= _entries_valid(cache) < 16


_SLOW_WRITER = textwrap.dedent("""
    import sys, time
    from core.shape import frames

    class Slow:
        def __reduce__(self):  # pickled after the first megabyte reached the file
            open(sys.argv[2], "w").close()
            time.sleep(60)
            return (int, (0,))

    frames._cache_write(sys.argv[1], "0" * 40, [b"x" * (1 << 20), Slow()])
""")


def test_killed_cache_writer_leaves_no_entry_a_later_run_reads(tmp_path):
    from core.capture.meshes import open_capture
    from core.shape import frames

    cache, marker = tmp_path / "cache", tmp_path / "writing"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(cache), str(marker)],
                            cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert marker.exists()
        partial = list(cache.glob("*.tmp"))
        assert len(partial) == 1 and partial[0].stat().st_size >= 1 << 20
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    # The killed writer's bytes never became an entry.
    assert not (cache / ("0" * 40 + ".pkl")).exists()
    assert frames._cache_read(str(cache), "0" * 40) is None

    # A later run: the stale temporary file is removed, one of a writer still at work is kept,
    # and every entry it writes is whole.
    stale = partial[0]
    old = time.time() - 2 * frames.STALE_TEMP
    os.utime(stale, (old, old))
    young = cache / "tmpyoung.tmp"
    young.write_bytes(b"partial")
    capture = open_capture(boxes(tmp_path / "seq", 2))
    first = list(frames.analyse_sequence(capture, jobs=1, cache=str(cache)))
    assert not stale.exists() and young.exists()
    young.unlink()
    assert _entries_valid(cache) == 2

    # An entry cut short (a disk that filled up under an older writer) is computed again.
    entry = cache / (frames.cache_key(capture, 0, frames.ShapeParams()) + ".pkl")
    entry.write_bytes(entry.read_bytes()[:100])
    assert frames._cache_read(str(cache), entry.stem) is None
    again = list(frames.analyse_sequence(capture, jobs=1, cache=str(cache)))
    assert _entries_valid(cache) == 2
    assert [s.topology.signature for *_, s in again] == [s.topology.signature for *_, s in first]


def test_interrupt_while_writing_a_cache_entry_removes_its_temporary_file(tmp_path,
                                                                         monkeypatch):
    from core.shape import frames

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(frames.pickle, "dump", interrupted)
    with pytest.raises(KeyboardInterrupt):
        frames._cache_write(str(tmp_path), "1" * 40, object())
    assert list(tmp_path.iterdir()) == []


def test_outputs_are_renamed_all_or_none_with_signals_held(tmp_path, monkeypatch):
    """A SIGTERM that arrives while the outputs are renamed waits until all are in place."""
    outputs = batch.Outputs()
    finals = [tmp_path / "r.json", tmp_path / "r.bvh"]
    for final in finals:
        Path(outputs.temp(str(final))).write_text("x")
    real_replace = os.replace
    calls = []

    def replace(a, b):
        if not calls:
            os.kill(os.getpid(), signal.SIGTERM)  # deferred until the block ends
            time.sleep(0.05)
        calls.append(b)
        real_replace(a, b)

    monkeypatch.setattr(batch.os, "replace", replace)
    with pytest.raises(batch.Terminated):
        with batch.sigterm_as_interrupt():
            outputs.commit()
    assert all(f.read_text() == "x" for f in finals) and outputs.committed


def test_a_stopped_worker_finishes_the_file_it_is_writing(tmp_path):
    """SIGTERM (how ``stop_pool`` ends a worker) that arrives inside ``whole_writes`` waits for
    the block to end and then ends the process, with the file whole; a process whose SIGTERM is
    handled elsewhere (the batch command) keeps its own handler."""
    out = tmp_path / "entry"
    code = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from core.workers import whole_writes
        if len(sys.argv) > 1:
            signal.signal(signal.SIGTERM, lambda *a: print("own handler", flush=True))
        with whole_writes():
            os.kill(os.getpid(), signal.SIGTERM)
            with open({str(out)!r}, "w") as fh:
                fh.write("whole")
        print("after the block", flush=True)
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == -signal.SIGTERM, done.stderr
    assert out.read_text() == "whole"
    assert "after the block" not in done.stdout
    out.unlink()
    done = subprocess.run([sys.executable, "-c", code, "own"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["own", "handler", "after", "the", "block"]
    assert out.read_text() == "whole"
