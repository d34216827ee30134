"""Command-line entry points: `scfusion` and its subcommands.

The top layer wires the layers below together: here the simulator registers its `sim:SEED` source
scheme with the sensor layer's registry (which never imports the simulator). Every process that
imports a runner, worker processes included, gets it.
"""

from sim_sensor.source import register as _register_sim_source

_register_sim_source()
