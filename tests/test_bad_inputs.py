"""Bad input never hangs (issue 15): every case of the corpus (tests/bad_inputs.py) through
``batch.main`` in this process ends within 30 s with its exit status and one line naming the file
or option, no traceback and no output file."""

import time

import pytest

import batch
from bad_inputs import CASES, build, multiview_base

#: Seconds a bad input may take (issue 15); the cases take 0-3 s each here.
BOUND = 30.0


@pytest.fixture(scope="session")
def mv_base(tmp_path_factory):
    return multiview_base(tmp_path_factory.mktemp("mv_base"))


def test_corpus_is_large_enough():
    assert len(CASES) >= 40 and len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_ends_with_one_line(case, tmp_path, mv_base, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    built, argv, out = build(case, tmp_path, mv_base)
    t0 = time.perf_counter()
    status = batch.main(["batch.py", *argv])
    elapsed = time.perf_counter() - t0
    captured = capsys.readouterr()
    text = captured.out + captured.err
    assert status == case.status, text[-2000:]
    assert elapsed < BOUND
    assert "Traceback" not in text and "internal error" not in text and "Warning" not in text
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith("batch.py: ")
    for expected in built.expect:
        assert expected in last, last
    assert list(out.iterdir()) == []
    assert not list(tmp_path.glob("**/.r.*")), "a temporary output was left behind"
