"""Issue 32's adversarial probe, rerun: each case drives the installed `scfusion` (this repository's
command line, `python -m runners.cli`, and its Python API) the way a careless or unlucky user would,
checks what happened (exit status, stderr, files, processes) and prints one markdown table row per
check:

    .venv/bin/python docs/demos/reliability_probe.py [--out DIR] [--case N ...]

| # | case | expected | observed | held |

The script exits 1 if any row did not hold. A case that cannot run here is a row "not run (why)",
which counts as not held only when the case itself crashed. Every child process has a timeout, so
the probe never hangs; the whole probe takes a few minutes on 2 cores (short `sim:0` runs of 20 and
150 frames, rendered once into the simulator's cache).

--out DIR keeps every run folder and input the cases made, and table.md; without it they go into a
temporary folder that is removed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "runners.cli"]
ENV = {**os.environ, "COLUMNS": "200"}  # wide enough that no message is wrapped
SIM = ["sim:0", "--sim-frames", "20"]  # a short simulated run (rendered once, then cached)
RUN_TIMEOUT_S = 300


@dataclass
class Row:
    case: str
    expected: str
    observed: str
    held: str  # "yes", "no", or "not run (why)"


@dataclass
class Done:
    """A finished command: exit status (None: killed at its timeout), output, wall seconds."""

    returncode: int | None
    stdout: str
    stderr: str
    seconds: float


# --- helpers ---------------------------------------------------------------------------------------

def scfusion(*args: str, timeout: float = RUN_TIMEOUT_S) -> Done:
    """Run `scfusion ARGS` to its end (or its timeout, which kills it and every process it started)."""
    return finish(start(*args), timeout)


def start(*args: str) -> subprocess.Popen:
    """Start `scfusion ARGS` in a session of its own (its process group: the command and its workers)."""
    return subprocess.Popen([*CLI, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def finish(process: subprocess.Popen, timeout: float, started: float | None = None) -> Done:
    """Wait for a started process; at the timeout kill its whole process group."""
    started = time.monotonic() if started is None else started
    try:
        stdout, stderr = process.communicate(timeout=timeout)
        code: int | None = process.returncode
    except subprocess.TimeoutExpired:
        kill_group(process)
        stdout, stderr = process.communicate()
        code = None
    return Done(code, stdout, stderr, time.monotonic() - started)


def kill_group(process: subprocess.Popen) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def python(code: str, *args: str, timeout: float = RUN_TIMEOUT_S) -> Done:
    """Run a small Python program in a fresh interpreter of this environment."""
    started = time.monotonic()
    process = subprocess.Popen([sys.executable, "-c", code, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    return finish(process, timeout, started)


def error_lines(done: Done) -> list[str]:
    return [line for line in done.stderr.splitlines() if line.strip()]


def one_line_error(done: Done) -> tuple[bool, str]:
    """Whether a command failed as a user's mistake should: a non-zero exit status, exactly one line
    on stderr, no traceback; and what was seen."""
    lines = error_lines(done)
    held = (done.returncode not in (0, None) and len(lines) == 1 and "Traceback" not in done.stderr)
    return held, f"exit {done.returncode}, {len(lines)} stderr line(s): {shorten(' / '.join(lines[:3]))}"


def shorten(text: str, limit: int = 160) -> str:
    text = text.replace("|", "\\|").replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def yes(held: bool) -> str:
    return "yes" if held else "no"


def run_status(folder: Path) -> str | None:
    """run.json's status, or None where the folder or its run.json is absent or unreadable."""
    try:
        return json.loads((folder / "run.json").read_text()).get("status")
    except (OSError, ValueError):
        return None


def processes() -> dict[int, tuple[int, int, str, str]]:
    """{pid: (parent pid, process group, state, command line)} of every process now."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (name) "
        found[int(entry.name)] = (int(fields[1]), int(fields[2]), fields[0], cmdline)
    return found


def thread_count(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Threads:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def holds_signals(pid: int) -> bool:
    """Whether the process catches SIGINT now (the command installed its handlers)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    except OSError:
        pass
    return False


def small_finished_run(work: Path) -> Path:
    """A finished mapping-only run of 20 simulated frames (made once, shared by the cases)."""
    folder = work / "small-run"
    if run_status(folder) != "complete":
        done = scfusion("run", *SIM, "--no-completion", "--out", str(folder), "--no-progress", "--overwrite")
        if run_status(folder) != "complete":
            raise RuntimeError(f"the small run did not finish: exit {done.returncode}: {shorten(done.stderr[-300:])}")
    return folder


# --- the cases ---------------------------------------------------------------------------------------

API_AFTER_CLOSE = r"""
import json
from scfusion_ti import load_config, open_sequence, reconstruction
from scfusion_ti.errors import SystemClosedError

sequence = open_sequence("sim:0", sim_frames=20)
config = load_config(overrides=["pipeline.completion=false"])
frames = list(sequence)
with reconstruction(config, sequence) as old:
    for frame in frames[:10]:
        old.integrate(frame)
live = reconstruction(config, sequence)  # takes the old map's memory from the pool
for frame in frames[:5]:
    live.integrate(frame)
before = int((live.export()["state"] == 2).sum())
calls = {}
for name, call in (("export", lambda: old.export()), ("integrate", lambda: old.integrate(frames[-1]))):
    try:
        call()
        calls[name] = {"raised": None, "message": ""}
    except Exception as error:
        calls[name] = {"raised": type(error).__name__, "closed_error": isinstance(error, SystemClosedError),
                       "message": str(error)}
after = int((live.export()["state"] == 2).sum())
live.close()
print("RESULT " + json.dumps({"calls": calls, "before": before, "after": after}))
"""


def case_api_after_close(work: Path) -> list[Row]:
    expected = ("export() and integrate() on the closed system raise a one-line SystemClosedError; "
                "the live map keeps its occupied count")
    done = python(API_AFTER_CLOSE)
    results = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    if not results:
        return [Row("Python API after close", expected,
                    f"crashed: exit {done.returncode}: {shorten(done.stderr.strip()[-300:])}", "no")]
    result = json.loads(results[0][len("RESULT "):])
    rows = []
    for name, call in result["calls"].items():
        held = bool(call.get("closed_error")) and "\n" not in call["message"] and call["message"] != ""
        observed = f"{call['raised']}: {shorten(call['message'], 110)}; occupied {result['before']} -> {result['after']}"
        rows.append(Row(f"Python API: old.{name}() after a second system opened", expected, observed,
                        yes(held and result["before"] == result["after"])))
    return rows


def case_huge_thread_count(work: Path) -> list[Row]:
    expected = "non-zero exit within 10 s, one line, no traceback, never more than 64 threads"
    started = time.monotonic()
    process = start("run", *SIM, "--threads", "100000", "--out", str(work / "threads"), "--no-progress")
    most_threads, most_children = 0, 0
    while process.poll() is None and time.monotonic() - started < 60:
        children = [pid for pid, (parent, *_rest) in processes().items() if parent == process.pid]
        most_threads = max(most_threads, thread_count(process.pid) + sum(thread_count(pid) for pid in children))
        most_children = max(most_children, len(children))
        time.sleep(0.01)
    done = finish(process, 10, started)
    held, seen = one_line_error(done)
    held = held and done.seconds <= 10 and most_threads <= 64
    return [Row("run --threads 100000", expected,
                f"{seen}; {done.seconds:.1f} s; at most {most_threads} threads, {most_children} child processes",
                yes(held))]


def case_early_sigint(work: Path) -> list[Row]:
    expected = "non-zero exit (130), no traceback, no folder marked complete"
    rows = []
    for delay in (0.15, 0.3, 0.45):
        out = work / f"sigint-{delay}"
        started = time.monotonic()
        process = start("run", *SIM, "--out", str(out), "--no-progress")
        time.sleep(max(0.0, delay - (time.monotonic() - started)))
        held_signals = holds_signals(process.pid)
        process.send_signal(signal.SIGINT)
        done = finish(process, RUN_TIMEOUT_S, started)
        status = run_status(out)
        held = done.returncode not in (0, None) and "Traceback" not in done.stderr and status != "complete"
        lines = error_lines(done)
        observed = (f"exit {done.returncode}; handlers installed when signalled: {'yes' if held_signals else 'no'}; "
                    f"folder {'absent' if not out.exists() else 'status ' + str(status)}; "
                    f"stderr: {shorten(' / '.join(lines[-2:]), 120)}")
        rows.append(Row(f"SIGINT {delay} s after `run` starts", expected, observed, yes(held)))
    return rows


def benchmark_command() -> tuple[str | None, str]:
    """`accuracy` (the scene benchmark's new name), else `benchmark` (its old one, which prints a
    note about the rename); None if neither answers --help, and the last line each refusal printed."""
    refusals = []
    for name in ("accuracy", "benchmark"):
        done = scfusion(name, "--help", timeout=60)
        if done.returncode == 0:
            return name, ""
        refusals.append(f"{name} --help: exit {done.returncode}: {(error_lines(done) or [''])[-1]}")
    return None, "; ".join(refusals)


def case_empty_baseline(work: Path) -> list[Row]:
    expected = "the gate refused: non-zero exit, one line, not 'passed'"
    name, refusals = benchmark_command()
    if name is None:
        return [Row("benchmark --baseline with runs {}", expected, shorten(refusals),
                    "not run (neither `benchmark` nor `accuracy` answers --help)")]
    # scfusion_ti/bench/baseline.py: a record of protocol stream with --frames 20 ("stream-20f"),
    # room 0, the mapping method, and no finished run.
    definition = {"key": "stream-20f", "label": "full 30 Hz stream (900 frames); here a trajectory of 20 frames (--frames)",
                  "trajectory_frames": 20, "every": 1, "default_rooms": 5, "sync": True, "rate_hz": 0.0}
    record = {"format": "scfusion-benchmark-baseline", "format_version": 1,
              "identity": {"scfusion": "0.1.0", "command": "hand-made", "settings": [], "config": {},
                           "weights": {"name": "none", "sha256": None}, "machine": "none", "created": "now"},
              "protocols": {"stream-20f": {"definition": definition, "rooms": [0],
                                           "methods": {"mapping": "Mapping only"}, "runs": {}}}}
    baseline = work / "empty-baseline.json"
    baseline.write_text(json.dumps(record, indent=1) + "\n")
    out = work / "benchmark"
    done = scfusion(name, "--out", str(out), "--protocol", "stream", "--frames", "20", "--rooms", "1",
                    "--method", "mapping", "--workers", "1", "--baseline", str(baseline))
    held, seen = one_line_error(done)
    passed = "passed" in (done.stdout + done.stderr).lower()
    runs_made = [path for path in out.rglob("run.json")] if out.exists() else []
    return [Row(f"{name} --baseline with runs {{}}", expected,
                f"{seen}; {len(runs_made)} run(s) made; {done.seconds:.1f} s", yes(held and not passed))]


def case_two_runs_one_out(work: Path) -> list[Row]:
    expected = "one exits 0 with a complete, intact folder; the other is refused in one line"
    out = work / "shared-out"
    first = start("run", *SIM, "--no-completion", "--out", str(out), "--no-progress")
    second = start("run", *SIM, "--no-completion", "--out", str(out), "--no-progress")
    done = [finish(first, RUN_TIMEOUT_S), finish(second, RUN_TIMEOUT_S)]
    winners = [d for d in done if d.returncode == 0]
    losers = [d for d in done if d.returncode != 0]
    loser_held, loser_seen = one_line_error(losers[0]) if len(losers) == 1 else (False, "no single loser")
    intact, why = folder_intact(out)
    held = len(winners) == 1 and loser_held and intact
    observed = (f"exits {[d.returncode for d in done]}; loser: {loser_seen}; winner's folder: {why}")
    return [Row("two `run` with the same --out at once", expected, observed, yes(held))]


def folder_intact(folder: Path) -> tuple[bool, str]:
    """A complete run folder: run.json complete, every output it lists present, no staging left, a
    readable map.npz."""
    try:
        record = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError) as error:
        return False, f"no readable run.json ({error})"
    missing = [name for name in record.get("outputs", []) if not (folder / name).is_file()]
    staging = [path.name for path in folder.iterdir() if path.name.startswith(".staging")]
    try:
        with zipfile.ZipFile(folder / "map.npz") as archive:
            damaged = archive.testzip()
    except (OSError, zipfile.BadZipFile) as error:
        damaged = str(error)
    held = record.get("status") == "complete" and not missing and not staging and damaged is None
    return held, (f"status {record.get('status')}, {len(record.get('outputs', []))} outputs, missing {missing}, "
                  f"staging {staging}, map.npz {'ok' if damaged is None else 'damaged: ' + damaged}")


def case_one_line_errors(work: Path) -> list[Row]:
    expected = "non-zero exit, one line, no traceback"
    rows = []
    notes = work / "notes.txt"
    notes.write_text("these are not weights\n")
    done = scfusion("run", *SIM, "--checkpoint", str(notes), "--out", str(work / "text-checkpoint"), "--no-progress")
    held, seen = one_line_error(done)
    rows.append(Row("a text file as --checkpoint", expected, seen, yes(held)))

    done = scfusion("run", *SIM, "--no-completion", "--out", str(work / ("n" * 300)), "--no-progress")
    held, seen = one_line_error(done)
    rows.append(Row("--out whose last name is 300 bytes", expected, seen, yes(held)))

    deep = work.joinpath(*(["d" * 200] * 21))  # over 4,096 bytes
    done = scfusion("run", *SIM, "--no-completion", "--out", str(deep), "--no-progress")
    held, seen = one_line_error(done)
    rows.append(Row(f"--out path of {len(os.fsencode(deep))} bytes", expected, seen,
                    yes(held and not (work / ("d" * 200)).exists())))

    source = small_finished_run(work)
    intact, truncated = work / "eval-intact", work / "eval-truncated"
    for copy in (intact, truncated):
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(source, copy)
    data = (truncated / "map.npz").read_bytes()
    (truncated / "map.npz").write_bytes(data[: len(data) // 2])
    control = scfusion("eval-scene", str(intact))
    done = scfusion("eval-scene", str(truncated))
    held, seen = one_line_error(done)
    rows.append(Row("eval-scene on a run whose map.npz is cut to half", expected + " (the intact copy: exit 0)",
                    f"{seen}; intact copy: exit {control.returncode}", yes(held and control.returncode == 0)))
    return rows


def case_sigkill_leaves_no_worker(work: Path) -> list[Row]:
    return [sigkill_run(work / "sigkill-at-start", 0.0), sigkill_run(work / "sigkill-mid-run", 3.0)]


def sigkill_run(out: Path, after_s: float) -> Row:
    """SIGKILL a run `after_s` seconds after its worker processes appeared; are they gone 2 s later?"""
    case = f"SIGKILL of a run with completion on, {after_s:.0f} s after its workers started"
    expected = "no worker process of the run alive 2 s after SIGKILL"
    process = start("run", "sim:0", "--sim-frames", "150", "--rate", "30", "--out", str(out), "--no-progress")
    try:
        workers = wait_for_workers(process.pid, timeout=120)
        if not workers:
            done = finish(process, RUN_TIMEOUT_S)
            return Row(case, expected,
                       f"crashed: no worker process seen (exit {done.returncode}: {shorten(done.stderr[-200:])})", "no")
        time.sleep(after_s)
        running = process.poll() is None
        os.kill(process.pid, signal.SIGKILL)
        killed = time.monotonic()
        process.wait(timeout=30)
        alive = workers
        while alive and time.monotonic() - killed < 2.0:
            alive = [pid for pid in workers if is_alive(pid)]
            time.sleep(0.05)
        seen = f"{len(workers)} worker(s) {workers}, run {'still running' if running else 'already ended'} at the kill"
        if alive:
            return Row(case, expected, f"{seen}; alive 2 s after: {alive}", "no")
        return Row(case, expected, f"{seen}; all gone {time.monotonic() - killed:.2f} s after", yes(running))
    finally:
        kill_group(process)  # whatever is left of the session this case started
        process.communicate()


def wait_for_workers(pid: int, timeout: float) -> list[int]:
    """The run's completion worker processes (its descendants in its own session), once there are
    as many as pipeline.worker_processes (2) or a few seconds after the first appeared."""
    deadline, first_seen = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        table = processes()
        workers = sorted(other for other, (parent, group, state, cmdline) in table.items()
                         if other != pid and (parent == pid or group == pid) and state != "Z"
                         and "worker_child" in cmdline)
        if len(workers) >= 2 or (first_seen is not None and time.monotonic() - first_seen > 5):
            return workers
        if workers and first_seen is None:
            first_seen = time.monotonic()
        if pid not in table or table[pid][2] == "Z":
            return workers
        time.sleep(0.05)
    return []


def is_alive(pid: int) -> bool:
    """Running, that is, present and not a zombie (a zombie has exited; only its entry is left)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


WRITE_SENS = r"""
import sys
from scfusion_ti import open_sequence
from scfusion_ti.sensor.sens_writer import write_sens

frames = list(open_sequence("sim:0", sim_frames=20))
count = write_sens(sys.argv[1], frames, frames[0].intrinsics)
print("RESULT", count)
"""


def case_bad_inputs(work: Path) -> list[Row]:
    rows = []
    noise = work / "random.pt"
    noise.write_bytes(os.urandom(4096))
    done = scfusion("run", *SIM, "--checkpoint", str(noise), "--out", str(work / "random-checkpoint"), "--no-progress")
    held, seen = one_line_error(done)
    rows.append(Row("random bytes as --checkpoint", "one line, non-zero exit, no mention of weights_only", seen,
                    yes(held and "weights_only" not in done.stderr)))

    expected = "the run goes on with the complete frames; summary.md carries the truncation warning"
    sens = work / "room0.sens"
    written = python(WRITE_SENS, str(sens))
    if "RESULT" not in written.stdout or not sens.is_file():
        return rows + [Row("a .sens cut in the middle", expected,
                           f"could not write the .sens: exit {written.returncode}: {shorten(written.stderr[-200:])}",
                           "not run (scfusion_ti's .sens writer failed here)")]
    data = sens.read_bytes()
    sens.write_bytes(data[: len(data) // 2])
    out = work / "truncated-sens"
    done = scfusion("run", str(sens), "--no-completion", "--out", str(out), "--no-progress")
    summary = (out / "summary.md").read_text() if (out / "summary.md").is_file() else ""
    warnings = [line for line in summary.splitlines() if "warning" in line.lower() and "truncated" in line]
    observed = (f"exit {done.returncode}; summary.md {'present' if summary else 'absent'}; "
                f"warning: {shorten(warnings[0], 120) if warnings else 'none'}")
    rows.append(Row(f"a .sens of {written.stdout.split()[-1]} frames cut to half its bytes", expected, observed,
                    yes(done.returncode == 0 and bool(warnings))))
    return rows


CASES = [
    (1, case_api_after_close),
    (2, case_huge_thread_count),
    (3, case_early_sigint),
    (4, case_empty_baseline),
    (5, case_two_runs_one_out),
    (6, case_one_line_errors),
    (7, case_sigkill_leaves_no_worker),
    (8, case_bad_inputs),
]


# --- the runner ----------------------------------------------------------------------------------------

def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="keep the cases' folders and table.md here (default: a temporary folder)")
    parser.add_argument("--case", type=int, action="append", help="run only this case (repeatable)")
    options = parser.parse_args()
    work = options.out.resolve() if options.out else Path(tempfile.mkdtemp(prefix="reliability_probe-"))
    work.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    table = ["| # | case | expected | observed | held |", "|---|---|---|---|---|"]
    failed = 0
    try:
        for number, case in CASES:
            if options.case and number not in options.case:
                continue
            case_started = time.monotonic()
            try:
                rows = case(work)
            except Exception as error:  # noqa: BLE001 - a crashed case is a row, and the others still run
                rows = [Row(case.__name__, "", f"crashed: {type(error).__name__}: {shorten(str(error))}", "no")]
            for row in rows:
                failed += row.held == "no"
                table.append(f"| {number} | {row.case} | {row.expected} | {row.observed} | {row.held} |")
            print(f"case {number} ({case.__name__}): {time.monotonic() - case_started:.0f} s", file=sys.stderr, flush=True)
    finally:
        if options.out is None:
            shutil.rmtree(work, ignore_errors=True)
    text = "\n".join(table) + "\n"
    print(text)
    print(f"{failed} row(s) did not hold; {time.monotonic() - started:.0f} s in all")
    if options.out is not None:
        (work / "table.md").write_text(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
