"""The benchmarks' logic, one module per benchmark; arrays, dataclasses and dicts in and out, no
command-line code (the typer entry points of the command line parse, call in here and print).

- backend: per-box timings of the back-end's operations against references in the same run
  (`scfusion speed backend`), on the map of room_scan;
- frontend: our input processing + mapping against Open3D's TSDF integration (`scfusion speed frontend`);
- completion: the completion network's forward time per width (`scfusion speed completion`);
- drift: mapping accuracy under pose drift against a room's ground truth (`scfusion speed drift`);
- scene: the paper's table 2 on held-out simulated rooms (`scfusion accuracy`); scene_plan: its
  methods, protocols and jobs, and how the rooms' scores add up;
- sweep: back-end settings (CRF, fusion) compared on validation rooms, every variant of a room in one
  process (`scfusion sweep`);
- baseline: a benchmark's record as a baseline file and the regression gate against one
  (`scfusion accuracy --save-baseline / --baseline`).

Torch, Taichi and Open3D are imported inside the functions that need them: the CLI imports these
modules at start-up for their defaults.
"""
