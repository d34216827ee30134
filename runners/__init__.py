"""Command-line entry points: `scfusion` and its subcommands.

The top layer wires the layers below together: here the simulator registers its `sim:SEED` source
scheme with the sensor layer's registry (which never imports the simulator). Every process that
imports a runner, worker processes included, gets it.

In the `scfusion` command itself, stop signals (Ctrl-C, SIGTERM, SIGHUP) are held first, before
anything heavy is imported: one that arrives while starting is acted on by `runners/cli.py`, not
raised inside an import (scfusion_ti/run/signals.py).
"""

from scfusion_ti.run.signals import hold_if_scfusion_command

hold_if_scfusion_command()

import os  # noqa: E402

# numpy's OpenBLAS on one thread in our processes, set before numpy loads (a user's setting wins):
# its idle workers spin after each call, and on a 2-core machine that is a core taken from the
# front-end (docs/RESULTS.md, "A core lost to OpenBLAS"); the per-frame path avoids BLAS anyway
# (geometry.compose), this covers the rest (readers, kiss-icp's own numpy, the back-end's).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from sim_sensor.source import register as _register_sim_source  # noqa: E402 - after the signals are held

_register_sim_source()
