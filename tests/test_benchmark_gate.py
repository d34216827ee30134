"""The benchmark gate end to end on the shipped system: the quick suite (held-out room 0, a 20-frame
stream, ours w/o CRF with the shipped weights) against the committed baseline, once as shipped (the
gate passes) and once with completion switched off (it fails), both runs started together and each
reused by several tests. The committed baseline was made by the command in its identity.command:

    scfusion accuracy --out runs/quick_baseline --protocol stream --frames 20 --rooms 1 \\
        --method ours_no_crf --workers 1 --save-baseline tests/data/benchmark_quick_baseline.json

Latency is reported but not gated here (--latency-tolerance 0): the baseline's timings are the 2-core
VM's, and the suite may run on any machine. The comparison's rules: tests/test_benchmark_baseline.py.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from scfusion_ti.bench import baseline as gate

REPO_ROOT = Path(__file__).resolve().parents[1]
COMMITTED = REPO_ROOT / "tests" / "data" / "benchmark_quick_baseline.json"
QUICK_SUITE = ("--protocol", "stream", "--frames", "20", "--rooms", "1", "--method", "ours_no_crf")
DEGRADED = ("--set", "pipeline.completion=false")  # mapping only: no label, no completed geometry


def _benchmark(out: Path, *more: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "runners.cli", "accuracy", "--out", str(out), *QUICK_SUITE, "--workers", "1",
         "--baseline", str(COMMITTED), "--latency-tolerance", "0", "--save-baseline", str(out / "saved.json"), *more],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "COLUMNS": "200"},
    )


def _run_suites(root: Path) -> dict[str, dict]:
    """The shipped and the degraded quick suite, run at the same time (one run each at a time: two
    processes on two cores); each one's exit status, output and folder."""
    folders = {name: root / name for name in ("shipped", "degraded")}
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)  # a retry resumes: finished runs are kept
    started = {"shipped": _benchmark(folders["shipped"]), "degraded": _benchmark(folders["degraded"], *DEGRADED)}
    done = {}
    for name, process in started.items():
        stdout, stderr = process.communicate(timeout=900)
        done[name] = {"returncode": process.returncode, "stdout": stdout, "stderr": stderr, "out": str(folders[name])}
    return done


@pytest.fixture(scope="module")
def suites(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> dict[str, tuple[SimpleNamespace, Path]]:
    """The two suites once per test session: under xdist the first worker to get here runs them and
    the others read its results (a lock in the session's shared temporary folder), rather than each
    worker running its own."""
    if worker_id == "master":
        done = _run_suites(tmp_path_factory.mktemp("gate"))
    else:
        shared = tmp_path_factory.getbasetemp().parent / "benchmark_gate"
        with open(f"{shared}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not (shared / "done.json").is_file():
                (shared / "done.json").parent.mkdir(exist_ok=True)
                (shared / "done.json").write_text(json.dumps(_run_suites(shared / "runs")))
            done = json.loads((shared / "done.json").read_text())
    return {name: (SimpleNamespace(**result), Path(result["out"])) for name, result in done.items()}


def test_the_committed_baseline_is_the_quick_suite_of_the_shipped_system() -> None:
    record = gate.load_baseline(COMMITTED)
    command = shlex.split(record["identity"]["command"])
    assert " ".join(QUICK_SUITE) in " ".join(command) and record["identity"]["settings"] == []
    assert list(record["protocols"]) == ["stream-20f"] and record["protocols"]["stream-20f"]["rooms"] == [0]
    shipped = gate.shipped_weights_path()
    assert record["identity"]["weights"]["sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest(), (
        "the shipped weights changed: once the gate passes against this baseline, record a new one with the "
        "command in its identity.command")


@pytest.mark.slow
def test_the_shipped_system_passes_the_gate(suites) -> None:
    done, out = suites["shipped"]
    assert done.returncode == 0, done.stderr[-2000:]
    assert "benchmark gate passed against" in done.stdout and "IoU change against the baseline" in done.stdout
    comparison = json.loads((out / gate.COMPARISON_FILE).read_text())
    assert comparison["passed"] and comparison["tolerance"] == 0.01
    gated = [m for m in comparison["metrics"] if m["gated"] and m["kind"] == "quality"]
    assert len(gated) == 26  # 11 classes and the mean on -s and -f, 2 geometric IoUs
    for metric in gated:
        assert set(metric["per_room"]) == {"0"}
        assert metric["delta"] is None or metric["delta"] >= -0.01, metric


@pytest.mark.slow
def test_the_saved_baseline_records_the_run_and_reproduces_the_verdict(suites) -> None:
    done, out = suites["shipped"]
    assert done.returncode == 0, done.stderr[-2000:]
    saved, committed = gate.load_baseline(out / "saved.json"), gate.load_baseline(COMMITTED)
    entry = saved["protocols"]["stream-20f"]
    assert entry["definition"]["trajectory_frames"] == 20 and entry["rooms"] == [0]
    assert saved["identity"]["weights"] == committed["identity"]["weights"]
    for room in ("0",):
        run = entry["runs"]["ours_no_crf"][room]
        assert 0 < run["quality"]["filled.IoU.Mean"] <= 1  # completion labelled something
        assert run["latency"]["per_frame.p95_ms"] > 0 and run["latency"]["stages.completion.count"] >= 1
    # Against itself every delta is zero; against the committed baseline the in-process verdict and
    # deltas are the command's.
    assert all(d.delta in (0, None) for d in gate.compare(saved, saved).deltas if d.kind == "quality")
    again = gate.compare(committed, saved, tolerance=0.01, latency_tolerance=0)
    written = json.loads((out / gate.COMPARISON_FILE).read_text())["metrics"]
    assert again.passed and [d.delta for d in again.deltas] == [m["delta"] for m in written]


@pytest.mark.slow
def test_a_degraded_config_fails_the_gate_with_one_line(suites) -> None:
    done, out = suites["degraded"]
    assert done.returncode == 1, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith(f"benchmark gate failed against {COMMITTED}: ") and "quality metric(s) dropped" in last
    assert "ours_no_crf filled.IoU" in last or "ours_no_crf surface.IoU" in last
    assert "note: config differs: pipeline.completion False (baseline True)" in done.stdout
    comparison = json.loads((out / gate.COMPARISON_FILE).read_text())
    failed = {m["metric"] for m in comparison["metrics"] if m["failed"]}
    assert not comparison["passed"] and "filled.IoU.Mean" in failed and "geometric.unobserved.IoU" in failed
    # The same drop passes a tolerance larger than it: the verdict is the tolerance's, not the settings'.
    degraded = gate.load_baseline(out / "saved.json")
    assert gate.compare(gate.load_baseline(COMMITTED), degraded, tolerance=1.0, latency_tolerance=0).passed


@pytest.mark.slow
def test_a_mismatched_baseline_fails_in_one_line_before_any_run(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    done = subprocess.run([sys.executable, "-m", "runners.cli", "accuracy", "--out", str(out), "--protocol", "stream",
                           "--frames", "10", "--rooms", "2", "--method", "ours_no_crf", "--baseline", str(COMMITTED)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    (line,) = [line for line in done.stderr.splitlines() if line.startswith("error: ")]
    assert "baseline protocol stream-20f" in line and "this run: stream-10f" in line
    assert not out.exists()  # refused before the first run


def test_a_missing_baseline_is_refused_before_any_run(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from runners.cli import app
    from scfusion_ti.errors import UserError

    out = tmp_path / "runs"
    missing = tmp_path / "no.json"
    result = CliRunner().invoke(app, ["accuracy", "--out", str(out), *QUICK_SUITE, "--baseline", str(missing)])
    assert isinstance(result.exception, UserError) and str(result.exception) == f"{missing}: baseline file not found"
    assert not out.exists()


def test_the_shipped_weights_path_is_the_predictor_s() -> None:
    from scfusion_ti.completion.predictor import SHIPPED_CHECKPOINT

    assert gate.shipped_weights_path() == SHIPPED_CHECKPOINT
