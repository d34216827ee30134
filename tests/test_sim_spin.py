"""Standing-spin scans (sim_sensor/trajectory_spin.py, `--path spin`): the camera stays at one roomy
spot near the room's centre and turns once per 180 frames, checked against the poses' own axes
and the scene's solids, not the planner's raster; the scan path through the cache, the source
and the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from scfusion_ti import labels
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.scannet import ScanNetReader
from sim_sensor import cache
from sim_sensor.freespace import OBSTACLE_BAND, in_band
from sim_sensor.primitives import Box, distance_to_primitives
from sim_sensor.recording_spec import RecordingSpec
from sim_sensor.rooms import Room, shell_primitives
from sim_sensor.scene import Scene, build_scene
from sim_sensor.sequence import plan_path, simulated_sequence
from sim_sensor.source import open_sim
from sim_sensor.trajectory_base import EYE_HEIGHT, MIN_CLEARANCE, Trajectory
from sim_sensor.trajectory_spin import ROOMY, SPOT_CLEARANCE, SPOT_TIE, plan_spin

TURN = 180  # frames per full turn: 6 s at 30 Hz
PITCH_BOUND = math.radians(20.0)  # the pitch swings between 0 and 20 degrees down
SCENES = [(0, "v1"), (1, "v1"), (3, "v1"), (9, "v1"), (2, "v2"), (4, "v2"), (10, "v2")]


@pytest.fixture(scope="module")
def spins() -> dict[tuple[int, str], tuple[Scene, Trajectory]]:
    scenes = {key: build_scene(*key) for key in SCENES}
    return {key: (scene, plan_spin(scene)) for key, scene in scenes.items()}


def _heading(poses: np.ndarray) -> np.ndarray:
    """Unwrapped heading (about world z, from +x) of each camera's optical axis."""
    forward = poses[:, :3, 2]
    return np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))


def _clearance(scene: Scene, xy: np.ndarray) -> float:
    """The distance from a standing person's column at `xy` (every height a walker's body fills)
    to the nearest solid in the way; 0 outside the room."""
    if not scene.room.contains_xy(xy[None]).all():
        return 0.0
    column = np.column_stack([np.tile(xy, (211, 1)), np.linspace(*OBSTACLE_BAND, 211)])
    return float(distance_to_primitives(column, [p for p in scene.primitives if in_band(p)]).min())


def _box_room(width: float, depth: float, *solids: Box) -> Scene:
    room = Room(polygon=((0.0, 0.0), (width, 0.0), (width, depth), (0.0, depth)), rects=((0.0, 0.0, width, depth),),
                height=2.6, wall_thickness=0.2, floor_thickness=0.2, ceiling_thickness=0.2, openings=())
    return Scene(seed=0, room=room, room_type="test", primitives=(*shell_primitives(room), *solids), pieces=())


@pytest.mark.parametrize("key", SCENES)
def test_the_camera_stands_still_at_eye_height_with_rigid_poses(spins, key) -> None:
    scene, spin = spins[key]
    assert len(spin) == 2 * TURN + 1  # a full scan: two whole turns, back to the first view
    np.testing.assert_allclose(spin.timestamps, np.arange(len(spin)) / 30.0)
    positions = spin.positions
    assert np.ptp(positions, axis=0).max() == 0.0
    assert EYE_HEIGHT[0] <= positions[0, 2] <= EYE_HEIGHT[1]
    rotations = spin.poses[:, :3, :3]
    np.testing.assert_allclose(np.transpose(rotations, (0, 2, 1)) @ rotations,
                               np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
    np.testing.assert_allclose(spin.poses[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(spin), 4)))
    assert np.all(spin.poses[:, 2, 1] < -0.9)  # image down is world down: upright, never rolled over
    np.testing.assert_allclose(spin.poses[:, 2, 0], 0.0, atol=1e-12)  # image rows level: no roll


@pytest.mark.parametrize("key", SCENES)
def test_it_turns_once_per_180_frames_and_nods_within_its_bound(spins, key) -> None:
    _, spin = spins[key]
    heading = _heading(spin.poses)
    np.testing.assert_allclose(heading[TURN::TURN] - heading[:-TURN:TURN], 2 * math.pi, atol=1e-9)
    np.testing.assert_allclose(np.diff(heading), 2 * math.pi / TURN, atol=1e-9)  # steady: 60 degrees/s
    np.testing.assert_allclose(spin.poses[-1], spin.poses[0], atol=1e-9)
    pitch = np.arcsin(spin.poses[:, 2, 2])  # the optical axis' elevation
    assert -PITCH_BOUND - 1e-9 <= pitch.min() and pitch.max() <= 1e-9
    assert np.ptp(pitch) > 0.9 * PITCH_BOUND  # it does nod
    np.testing.assert_allclose(pitch[TURN:], pitch[:-TURN], atol=1e-9)  # once per turn


@pytest.mark.parametrize("key", SCENES)
def test_the_spot_is_roomy_and_near_the_rooms_centre(spins, key) -> None:
    scene, spin = spins[key]
    spot = spin.positions[0, :2]
    np.testing.assert_array_equal(spin.loop_xy, spot[None])
    assert scene.room.contains_xy(spot[None]).all()
    room = _clearance(scene, spot)
    assert room >= SPOT_CLEARANCE
    assert distance_to_primitives(spin.positions[:1], scene.primitives).min() >= MIN_CLEARANCE  # all solids
    centre = scene.room.centroid_xy()
    # At least as roomy as the room's centre (clearance counted up to ROOMY; 6 cm for the raster's cells).
    assert min(room, ROOMY) >= min(_clearance(scene, centre), ROOMY) - SPOT_TIE - 0.06
    if _clearance(scene, centre) >= ROOMY + 0.06:  # the centre is roomy itself: the spot is there
        assert np.linalg.norm(spot - centre) < 0.05


def test_an_empty_room_is_spun_in_at_its_centre_and_a_room_too_tight_is_refused() -> None:
    spot = plan_spin(_box_room(4.0, 3.0), 10).positions[0, :2]
    np.testing.assert_allclose(spot, [2.0, 1.5], atol=0.025)
    # A table in the middle: the roomiest floor, 0.7 m from everything, lies between either short
    # side and its wall, and the middle of either strip is nearest the centre.
    table = Box(center=(2.0, 1.5, 0.4), half_size=(0.6, 0.5, 0.4), label=labels.TABLE, group=0)
    scene = _box_room(4.0, 3.0, table)
    spot = plan_spin(scene, 10).positions[0, :2]
    assert _clearance(scene, spot) >= 0.7 - SPOT_TIE - 0.01
    assert min(np.linalg.norm(spot - [0.7, 1.5]), np.linalg.norm(spot - [3.3, 1.5])) < 0.1
    with pytest.raises(RuntimeError, match="no spot to spin on"):
        plan_spin(_box_room(0.8, 0.8), 10)


def test_same_room_same_spin_and_a_longer_spin_begins_with_the_shorter(spins) -> None:
    scene, full = spins[(3, "v1")]
    np.testing.assert_array_equal(plan_spin(build_scene(3), 50).poses, full.poses[:50])
    np.testing.assert_array_equal(plan_spin(scene, 600).poses[: len(full)], full.poses)
    assert not np.allclose(spins[(0, "v1")][1].positions[0], full.positions[0])  # each room its own spot


def test_a_faster_camera_spins_faster_on_the_same_spot(spins) -> None:
    scene, full = spins[(3, "v1")]
    fast = plan_path(scene, 100, speed=2.0, path="spin")
    np.testing.assert_allclose(fast.poses, plan_spin(scene, 199).poses[::2], atol=1e-12)
    np.testing.assert_allclose(fast.timestamps, np.arange(100) / 30.0)  # still 30 Hz
    assert len(plan_spin(scene, None, speed=2.0)) == TURN + 1  # two turns in half the frames
    half = plan_spin(scene, 10, speed=1.5)  # between whole frames: the spin itself, not an interpolation
    np.testing.assert_allclose(np.diff(_heading(half.poses)), 1.5 * 2 * math.pi / TURN, atol=1e-9)
    with pytest.raises(ValueError, match="factor > 0"):
        plan_spin(scene, 10, speed=0.0)
    with pytest.raises(ValueError, match="unknown scan path"):
        plan_path(scene, 10, path="orbit")
    np.testing.assert_array_equal(plan_path(scene, 30).poses, plan_path(scene, 30, path="walk").poses)


def test_the_cache_keeps_the_walks_names_and_tells_the_spin_apart() -> None:
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480)) == "v1_room3_20f_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, path="walk")) == "v1_room3_20f_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, path="spin")) == "v1_room3_20f_spin_noisy_640x480"
    faster = cache.recording_key(RecordingSpec(3, None, False, 160, 120, speed=2.0, path="spin"))
    assert faster == "v1_room3_full_speed2x_spin_clean_160x120"


def test_an_unknown_scan_path_is_one_line_before_anything_renders(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    for opening in (lambda: cache.recording_for(RecordingSpec(3, 20, path="orbit")),
                    lambda: open_sim("sim:3", ReaderOptions(), frames=20, path="orbit")):
        with pytest.raises(UserError, match=r"sim:3: unknown scan path 'orbit' \(choose from walk, spin\)") as caught:
            opening()
        assert "\n" not in str(caught.value)
    assert not (tmp_path / "sim").exists()


def test_the_source_asks_for_the_walk_as_before_and_for_the_spin_by_name(monkeypatch) -> None:
    asked: list[RecordingSpec] = []

    def fake_recording_for(spec: RecordingSpec):
        asked.append(spec)
        raise KeyboardInterrupt  # stop before reading: only the request matters

    monkeypatch.setattr(cache, "recording_for", fake_recording_for)
    for path in ("walk", "spin"):
        with pytest.raises(KeyboardInterrupt):
            open_sim("sim:3", ReaderOptions(), frames=20, path=path)
    assert asked == [RecordingSpec(3, 20, True, every=1), RecordingSpec(3, 20, True, every=1, path="spin")]


def test_path_options_on_the_command_line() -> None:
    from runners.cli import app
    from runners.options import parse_scan_path

    assert parse_scan_path(None, "sim:0") == {} and parse_scan_path("walk", "sim:0") == {}
    assert parse_scan_path("spin", "sim:0") == {"path": "spin"}
    with pytest.raises(UserError, match="--path applies to sim: sources only"):
        parse_scan_path("spin", "/data/scan")
    runner = CliRunner()
    for command in (["sim", "1", "--out", "/nonexistent/x", "--path", "orbit"], ["run", "sim:1", "--path", "orbit"]):
        result = runner.invoke(app, command)
        assert isinstance(result.exception, UserError), result.output
        assert str(result.exception) == "--path: unknown scan path 'orbit' (choose from walk, spin)"


def test_a_small_spin_recording_renders_valid_depth(tmp_path: Path, monkeypatch) -> None:
    sequence = simulated_sequence(3, 4, width=64, height=48, path="spin")
    np.testing.assert_array_equal(sequence.trajectory.poses, plan_spin(build_scene(3), 4).poses)
    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    folder = cache.recording_for(RecordingSpec(3, 4, noise=True, width=64, height=48, path="spin"))
    assert folder.name == "v1_room3_4f_spin_noisy_64x48"
    frames = list(ScanNetReader(folder))
    assert [frame.index for frame in frames] == [0, 1, 2, 3]
    for frame in frames:
        np.testing.assert_allclose(frame.pose, sequence.trajectory.poses[frame.index], atol=1e-8)
        assert frame.depth.shape == (48, 64) and (frame.depth > 0).mean() > 0.7
        assert np.nanmax(frame.depth) < 8.0  # the room's walls, not the far plane
    room = json.loads((folder / "room.json").read_text())
    assert room["scan_path"] == "spin" and room["trajectory"]["length_m"] == 0.0
