#!/usr/bin/env python3
"""Set-up and entry points for a fresh machine: ``python3 scripts/dev.py demo|test|python ...``.

Creates (or reuses) the project's virtual environment at ``.venv/`` with the pinned versions of
``requirements.txt`` and runs, inside it:

- ``demo``: the main job on the built-in demo capture (``batch.py --demo``);
- ``test``: the whole test suite (pytest), which is exactly what ``.ci/run`` runs;
- ``python ARGS``: any command with the environment's Python.

The environment is rebuilt only when ``requirements.txt`` changes (its hash is stamped in
``.venv``). Needs Python 3.11 (bpy 5.0.1 from PyPI is built for 3.11 only).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv"
REQUIREMENTS = ROOT / "requirements.txt"
STAMP = VENV / ".reebrig-requirements.sha256"


def venv_python() -> Path:
    return VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def find_python311() -> str:
    if sys.version_info[:2] == (3, 11):
        return sys.executable
    for name in ("python3.11", "py -3.11"):
        exe = shutil.which(name.split()[0])
        if exe and name.startswith("python3.11"):
            return exe
    sys.exit("scripts/dev.py: Python 3.11 is needed (bpy 5.0.1 is built for 3.11 only); "
             f"this is {sys.version.split()[0]} and no python3.11 is on PATH")


def ensure_venv() -> Path:
    digest = hashlib.sha256(REQUIREMENTS.read_bytes()).hexdigest()
    python = venv_python()
    if python.exists() and STAMP.exists() and STAMP.read_text().strip() == digest:
        return python
    if not python.exists():
        print(f"setting up {VENV} (first run; downloads the pinned packages)", flush=True)
        subprocess.check_call([find_python311(), "-m", "venv", str(VENV)])
    subprocess.check_call([str(python), "-m", "pip", "install", "--disable-pip-version-check",
                           "-q", "-r", str(REQUIREMENTS)])
    STAMP.write_text(digest + "\n")
    return python


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("demo", "test", "python"):
        print(__doc__)
        return 2
    python = str(ensure_venv())
    command, rest = argv[0], argv[1:]
    if command == "demo":
        args = [python, str(ROOT / "batch.py"), "--demo", *rest]
    elif command == "test":
        args = [python, "-m", "pytest", *rest]
    else:
        args = [python, *rest]
    return subprocess.call(args, cwd=ROOT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
