#!/usr/bin/env python3
"""Set up .venv from the pinned constraints, then run the main job or the tests.

    python3 dev.py run [fsd run options]   # the simulated car with every service, recorded, with a report
    python3 dev.py test [pytest options]   # ruff + the test suite
    python3 dev.py fsd VERB ...            # any fsd verb inside the venv

Only the Python standard library is used here, so it works on a fresh machine with Python >= 3.11.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / "bin"


def ensure_env() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 - this file runs before the venv exists
        sys.exit("Python >= 3.11 is required")
    if not (BIN / "python").exists():
        print("creating .venv ...", flush=True)
        venv.create(VENV, with_pip=True)
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + (ROOT / "constraints.txt").read_bytes())
    stamp = VENV / ".fsd-installed"
    if stamp.exists() and stamp.read_text() == digest.hexdigest():
        return
    print("installing pinned dependencies (constraints.txt) ...", flush=True)
    pip = [str(BIN / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, "-c", "constraints.txt", "-e", ".[dev]"], cwd=ROOT, check=True)
    stamp.write_text(digest.hexdigest())


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("run", "test", "fsd"):
        print(__doc__)
        return 2
    ensure_env()
    verb, rest = argv[0], argv[1:]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if verb == "run":
        return subprocess.call([str(BIN / "fsd"), "run", *rest], cwd=ROOT, env=env)
    if verb == "fsd":
        return subprocess.call([str(BIN / "fsd"), *rest], cwd=ROOT, env=env)
    lint = subprocess.call([str(BIN / "ruff"), "check", "."], cwd=ROOT)
    tests = subprocess.call([str(BIN / "python"), "-m", "pytest", *rest], cwd=ROOT, env=env)
    return tests or lint


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
