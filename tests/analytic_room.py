"""Kept for tests/test_pipeline_worker.py's import only: the room is scfusion_ti.testing.analytic_room."""
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory  # noqa: F401
