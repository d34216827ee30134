"""SIGINT sent to `scfusion run` a few milliseconds after it starts: what each delay ends as.

Before `runners/__init__.py` holds the stop signals (scfusion_ti/run/signals.py), a SIGINT is the
interpreter's: killed by the signal (no output) while Python itself starts, or a KeyboardInterrupt
traceback from its imports; after, "stopped (SIGINT) while starting; nothing written", exit 130.
Usage: .venv/bin/python docs/demos/sigint_at_startup.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

DELAYS_MS = (0, 5, 10, 15, 20, 30, 40, 50, 60, 80, 120)
COMMAND = Path(sys.executable).with_name("scfusion")


def outcome(delay_ms: int, out: Path) -> str:
    process = subprocess.Popen([str(COMMAND), "run", "sim:0", "--sim-frames", "5", "--no-completion", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=out.parent)
    time.sleep(delay_ms / 1e3)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=300)
    if b"Traceback" in err:
        # Ours once the console script's `from runners.cli import main` is on the stack.
        return "traceback in our imports" if b"from runners.cli import main" in err else "traceback in Python's start-up"
    if process.returncode == -signal.SIGINT:
        return "killed by SIGINT, silent"
    if process.returncode == 130 and b"stopped (SIGINT) while starting" in err:
        return "130, one line"
    return f"exit {process.returncode}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    repeats = parser.parse_args().repeats
    print("| delay (ms) | outcomes |\n|---|---|")
    with tempfile.TemporaryDirectory() as scratch:
        for delay in DELAYS_MS:
            seen = Counter(outcome(delay, Path(scratch) / f"run_{delay}_{i}") for i in range(repeats))
            print(f"| {delay} | " + ", ".join(f"{name} x{count}" for name, count in seen.most_common()) + " |", flush=True)


if __name__ == "__main__":
    main()
