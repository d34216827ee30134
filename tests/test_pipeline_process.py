"""Runs the in-process pipeline tests (end to end, worker, pictures) in a pytest process of their own.

A test process may hold only about a dozen Taichi maps that allocated blocks: past that, Taichi
1.7.4 segfaults (taichi-dev/taichi#5777; the rest of the suite already uses 13). Those modules share
one map among themselves (`shared_maps`) and run only where SCFUSION_PIPELINE_CHILD=1, which this
driver sets for its child. To run one of them directly:

    SCFUSION_PIPELINE_CHILD=1 .venv/bin/python -m pytest tests/test_pipeline_worker.py
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from shared_maps import CHILD_ENV, IN_CHILD_MODULES

TESTS = Path(__file__).resolve().parent


def test_the_in_process_pipeline_tests_pass_in_their_own_process() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *(str(TESTS / m) for m in IN_CHILD_MODULES)],
        cwd=TESTS.parent, capture_output=True, text=True, timeout=900, env={**os.environ, CHILD_ENV: "1"},
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-6000:]
    assert " passed" in done.stdout.splitlines()[-1], done.stdout[-2000:]
