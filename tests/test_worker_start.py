"""Completion worker processes start safely from any caller and die with it (backend/worker_process.py,
backend/worker_child.py): a plain script without `if __name__ == "__main__":` and code fed to
`python -` get working workers (multiprocessing's spawn re-ran such a script in every worker, which
died in its bootstrapping phase, every box lost); the README's Python example runs with completion
on as a plain script and labels voxels; a SIGKILLed owner leaves no worker computing on, whether
the workers were started from its main thread or from another one."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from test_python_api import readme_python_example

pytestmark = pytest.mark.slow  # every case here starts worker processes or a script (make test-fast skips them)

REPO_ROOT = Path(__file__).resolve().parents[1]

# Picklable completers for the children, in a module of the caller's own folder (found in the
# child through the owner's sys.path).
FAKES = '''
import time
from dataclasses import dataclass

import numpy as np


@dataclass
class Prediction:
    labels: np.ndarray
    confidence: np.ndarray


class Quick:
    def complete(self, submap):
        labels = np.zeros(submap.shape[1:], np.uint8)
        return Prediction(labels, np.full(labels.shape, 0.5, np.float32))


class Sleeper:
    def complete(self, submap):
        time.sleep(float(submap[0, 0, 0, 0]))  # the warm-up's input asks for no sleep
        if submap[0, 0, 0, 0] > 0:
            raise AssertionError("the owner was killed long ago")
        labels = np.zeros(submap.shape[1:], np.uint8)
        return Prediction(labels, np.full(labels.shape, 0.5, np.float32))
'''

# No main guard: everything at module level, as a user writes a first script.
POOL_SCRIPT = '''
import numpy as np
from scfusion_ti.backend.messages import NetworkJob, Ticket
from scfusion_ti.backend.worker_process import ProcessCompletionWorker, ProcessWorkerPool
from scfusion_ti.config import load_config
from fakes import Quick

config = load_config()
pool = ProcessWorkerPool([ProcessCompletionWorker(Quick(), config.crf, config.fusion.label_weight_max, 16)
                          for _ in range(2)])
pool.start()
for number in range(3):
    pool.submit(NetworkJob(Ticket(number, (0, 0, 0), 0, 0), np.zeros((2, 16, 16, 16), np.float32)))
outcomes = [pool.wait(120) for _ in range(3)]
pool.close()
print("outcomes:", " ".join(type(outcome).__name__ for outcome in outcomes))
'''


def _python(args: list[str], cwd: Path, stdin: str | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=cwd, input=stdin, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("how", ["script", "stdin"])
def test_worker_processes_start_from_a_script_without_a_main_guard(tmp_path: Path, how: str) -> None:
    (tmp_path / "fakes.py").write_text(FAKES)
    if how == "script":
        (tmp_path / "no_guard.py").write_text(POOL_SCRIPT)
        done = _python(["no_guard.py"], tmp_path)
    else:  # as typed into `python` or piped into it: __main__ has no file
        done = _python(["-"], tmp_path, stdin=POOL_SCRIPT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "bootstrapping phase" not in done.stderr
    assert "outcomes: NetworkDone NetworkDone NetworkDone" in done.stdout, done.stderr[-3000:]


def test_a_completer_defined_in_the_scripts_main_is_refused_for_a_process_with_the_reason(tmp_path: Path) -> None:
    script = textwrap.dedent('''
        from scfusion_ti.backend.worker_process import can_pickle

        class MyCompleter:
            def complete(self, submap):
                raise NotImplementedError

        print("problem:", can_pickle(MyCompleter()))
    ''')
    (tmp_path / "mine.py").write_text(script)
    done = _python(["mine.py"], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "problem: it is defined in the script's __main__" in done.stdout


def test_the_readme_example_with_completion_on_runs_as_a_plain_script_and_labels_voxels(tmp_path: Path) -> None:
    example = readme_python_example()
    # Its comment invites dropping the override: completion on, the shipped network in worker processes.
    example = re.sub(r'overrides=\[\s*"pipeline\.completion=false"\s*\]', "overrides=[]", example)
    assert "pipeline.completion=false" not in example
    example += '\nprint("labelled voxels:", int((arrays["label"] > 0).sum()))\n'
    (tmp_path / "example.py").write_text(example)  # as written: no main guard
    done = _python(["example.py"], tmp_path, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "bootstrapping phase" not in done.stderr and "exited (code" not in done.stderr, done.stderr[-3000:]
    labelled = int(re.search(r"labelled voxels: (\d+)", done.stdout).group(1))
    assert labelled > 0, done.stdout + done.stderr[-3000:]


OWNER_SCRIPT = '''
import sys
import threading
import time

import numpy as np
from scfusion_ti.backend.messages import NetworkJob, Ticket
from scfusion_ti.backend.worker_process import ProcessCompletionWorker, ProcessWorkerPool
from scfusion_ti.config import load_config
from fakes import Sleeper

config = load_config()
pool = ProcessWorkerPool([ProcessCompletionWorker(Sleeper(), config.crf, config.fusion.label_weight_max, 16)
                          for _ in range(2)])
if sys.argv[1] == "thread":  # started from a thread that ends long before the owner does
    starter = threading.Thread(target=pool.start)
    starter.start()
    starter.join()
else:
    pool.start()
assert pool.start_warm_up().wait(120)
job_input = np.zeros((2, 16, 16, 16), np.float32)
job_input[0, 0, 0, 0] = 120.0  # seconds: Sleeper computes on long after its owner is gone, unless killed
for number in range(2):  # one job in each child
    pool.submit(NetworkJob(Ticket(number, (0, 0, 0), 0, 0), job_input))
time.sleep(1.0)
print("workers:", *pool.pids, flush=True)
time.sleep(600)
'''


def _running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (a dead child nobody has reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("started_from", ["main", "thread"])
def test_worker_processes_die_within_2_s_of_a_sigkill_of_their_owner(tmp_path: Path, started_from: str) -> None:
    (tmp_path / "fakes.py").write_text(FAKES)
    (tmp_path / "owner.py").write_text(OWNER_SCRIPT)
    owner = subprocess.Popen([sys.executable, "owner.py", started_from], cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    pids: list[int] = []
    try:
        line = owner.stdout.readline()
        while line and not line.startswith("workers:"):  # Taichi's banner (messages import its module)
            line = owner.stdout.readline()
        assert line.startswith("workers:"), owner.stderr.read() if owner.wait(10) is not None else ""
        pids = [int(pid) for pid in line.split()[1:]]
        assert len(pids) == 2 and all(_running(pid) for pid in pids)  # busy in their jobs, the starter thread gone
        owner.send_signal(signal.SIGKILL)
        owner.wait(10)
        killed = time.monotonic()
        while any(_running(pid) for pid in pids) and time.monotonic() - killed < 5.0:
            time.sleep(0.05)
        survivors = [pid for pid in pids if _running(pid)]
        assert not survivors and time.monotonic() - killed < 2.0, survivors
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.wait()
        for pid in pids:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
