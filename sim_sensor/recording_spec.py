"""What a simulated recording is made of, named without loading the simulator: the scan paths'
names and `RecordingSpec`, the room, length, sensor, image and camera path that the cache keys
(cache.py), that record.py renders and that the `sim:` source asks for (source.py).

A leaf of the recording modules (cache, record, sequence, source): it imports none of them, and
nothing heavier than the sensor models, so the command line checks a name without loading the
planners or the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from scfusion_ti.errors import UserError
from sim_sensor.sensors import DEFAULT_SENSOR, sensor_model

# The camera's path through the room: the hand-held walk (trajectory.py, the default) or a standing
# spin (trajectory_spin.py).
SCAN_PATHS = ("walk", "spin")


def check_scan_path(name: str) -> str:
    """A scan path's name (SCAN_PATHS), or a one-line UserError naming the known ones."""
    if name not in SCAN_PATHS:
        raise UserError(f"unknown scan path {name!r} (choose from {', '.join(SCAN_PATHS)})")
    return name


@dataclass(frozen=True)
class RecordingSpec:
    """One simulated recording: room `seed` of `generator`, along `path`, seen by `sensor`.

    frames: trajectory length at 30 Hz (None: a full scan of about two rounds of the room).
    noise: the sensor's depth noise (False: clean depth).
    width, height: the depth image (each None: the sensor's default resolution; see `resolved`).
    every: render only one frame in `every` (the skip-frame protocol renders 1 in 200, not all).
    generator: the room generator, v1 (the basic rooms: the benchmark's) or v2 (the family rooms),
        sim_sensor.scene.GENERATORS; the names are stored (room.json, cache keys), so they keep them.
    sensor: the depth sensor model (sim_sensor.sensors.SENSORS; kinect_v1 by default).
    speed: the camera that many times faster along the same path (still 30 Hz; > 0).
    path: the scan path, walk (the hand-held walk) or spin (a standing spin); SCAN_PATHS.
    """

    seed: int
    frames: int | None = 900
    noise: bool = True
    width: int | None = None
    height: int | None = None
    every: int = 1
    generator: str = "v1"
    sensor: str = DEFAULT_SENSOR
    speed: float = 1.0
    path: str = "walk"

    def resolved(self) -> RecordingSpec:
        """The same recording with its image size given: the sensor's default where not given
        (a UserError for an unknown sensor)."""
        width, height = sensor_model(self.sensor).resolution(self.width, self.height)
        return replace(self, width=width, height=height)
