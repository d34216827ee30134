"""Recording a simulated room: the ScanNet export the readers load, the ground-truth files, the
cache that renders once and atomically, and the `scfusion sim` command's errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from scfusion_ti import labels
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.scannet import ScanNetReader
from sim_sensor import cache, record
from sim_sensor.camera import scannet_intrinsics
from sim_sensor.recording_spec import RecordingSpec
from sim_sensor.scene import build_scene, family_of
from sim_sensor.source import register as register_sim_source
from sim_sensor.trajectory import plan_trajectory
from sim_sensor.voxelize import voxelize_room

register_sim_source()  # the `sim:SEED` scheme, as runners/__init__.py does for the CLI

SEED, FRAMES, WIDTH, HEIGHT = 4, 5, 160, 120


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("room")
    record.record(RecordingSpec(SEED, FRAMES, noise=False, width=WIDTH, height=HEIGHT), out, progress=False)
    return out


def test_recording_is_a_scannet_export_the_reader_loads(recording: Path) -> None:
    reader = ScanNetReader(recording)
    frames = list(reader)
    assert [f.index for f in frames] == list(range(FRAMES))
    np.testing.assert_allclose(reader.intrinsics, scannet_intrinsics(WIDTH, HEIGHT), atol=1e-6)
    assert reader.up_axis == "z" and reader.floor_height == 0.0
    poses = plan_trajectory(build_scene(SEED), FRAMES).poses
    for frame in frames:
        np.testing.assert_allclose(frame.pose, poses[frame.index], atol=1e-8)
        assert frame.depth.shape == (HEIGHT, WIDTH) and np.all(frame.depth > 0)  # no noise: no holes
        classes = cv2.imread(str(recording / "label" / f"{frame.index}.png"), cv2.IMREAD_UNCHANGED)
        assert classes.shape == (HEIGHT, WIDTH) and classes.dtype == np.uint8
        assert set(np.unique(classes)) <= set(range(1, labels.NUM_CLASSES))


def test_ground_truth_files(recording: Path) -> None:
    with np.load(recording / "gt_voxels.npz") as saved:
        grid, origin, voxel = saved["label"], saved["origin"], float(saved["voxel_size"])
    expected, expected_origin = voxelize_room(build_scene(SEED), 0.05)
    assert voxel == 0.05 and grid.dtype == np.uint8
    np.testing.assert_array_equal(grid, expected)
    np.testing.assert_allclose(origin, expected_origin)
    mesh = trimesh.load(recording / "gt_mesh.ply", process=False)
    colours = {tuple(c) for c in np.asarray(mesh.visual.face_colors)[:, :3]}
    assert colours <= {tuple(c) for c in labels.COLORS} and len(colours) >= 6
    preview = cv2.imread(str(recording / "preview.png"))
    assert preview.ndim == 3 and min(preview.shape[:2]) > 200
    room = json.loads((recording / "room.json").read_text())
    assert room["seed"] == SEED and room["frames"] == FRAMES and room["noise"] is False
    assert room["width"] == WIDTH and room["room"]["height"] == pytest.approx(build_scene(SEED).room.height)


def test_cache_renders_once_and_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    calls: list[Path] = []

    def fake_record(spec: RecordingSpec, out: Path, **options) -> None:
        calls.append(Path(out))
        (Path(out) / "depth").mkdir()
        if spec.frames == 13:
            raise KeyboardInterrupt  # interrupted half way
        (Path(out) / "room.json").write_text("{}")

    monkeypatch.setattr(cache, "record", fake_record)
    first = cache.recording_for(RecordingSpec(3, 20, noise=False, width=WIDTH, height=HEIGHT))
    again = cache.recording_for(RecordingSpec(3, 20, noise=False, width=WIDTH, height=HEIGHT))
    assert first == again and len(calls) == 1
    assert first.parent == tmp_path / "sim" and (first / "room.json").is_file()
    assert cache.recording_for(RecordingSpec(3, 21, noise=False, width=WIDTH, height=HEIGHT)) != first  # keyed by length
    with pytest.raises(KeyboardInterrupt):
        cache.recording_for(RecordingSpec(3, 13, noise=False, width=WIDTH, height=HEIGHT))
    assert sorted(p.name for p in (tmp_path / "sim").iterdir()) == sorted([first.name, cache.recording_key(RecordingSpec(3, 21, False, WIDTH, HEIGHT))])
    with pytest.raises(UserError):
        cache.recording_for(RecordingSpec(-1))


def test_cache_keys_keep_v1_names_and_tell_v2_rooms_apart(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The names v1 recordings had before v2 existed: caches made then stay valid.
    assert cache.recording_key(RecordingSpec(3, 20, False, 160, 120)) == "v1_room3_20f_clean_160x120"
    assert cache.recording_key(RecordingSpec(3, None, True, 640, 480, 200, "v1")) == "v1_room3_full_every200_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, False, 160, 120, generator="v2")) == "v1_v2rooms_room3_20f_clean_160x120"
    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    generators: list[str] = []

    def fake_record(spec: RecordingSpec, out: Path, **options) -> None:
        generators.append(spec.generator)
        (Path(out) / "room.json").write_text("{}")

    monkeypatch.setattr(cache, "record", fake_record)
    v1, v2 = (cache.recording_for(RecordingSpec(3, 20, noise=False, width=WIDTH, height=HEIGHT, generator=g))
              for g in ("v1", "v2"))
    assert v1 != v2 and generators == ["v1", "v2"]
    with pytest.raises(UserError, match="generator"):
        cache.recording_for(RecordingSpec(3, 20, generator="v3"))


def test_every_field_of_a_recording_spec_keys_the_cache_as_before_the_spec_existed() -> None:
    # Keys computed from the keyword arguments that recording_key took before RecordingSpec: cached
    # recordings keep their folders.
    spin = RecordingSpec(7, None, False, 848, 480, 200, "v2", "realsense_d435", 1.5, "spin")
    assert cache.recording_key(spin) == "v1_v2rooms_realsense_d435_room7_full_every200_speed1.5x_spin_clean_848x480"
    walk = RecordingSpec(7, 30, True, 320, 240, every=3, generator="v2", sensor="azure_kinect_nfov", speed=0.5)
    assert cache.recording_key(walk) == "v1_v2rooms_azure_kinect_nfov_room7_30f_every3_speed0.5x_noisy_320x240"
    # Without a size the key names the sensor's default resolution, as recording_for always passed it.
    assert cache.recording_key(RecordingSpec(3, 20)) == "v1_room3_20f_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, sensor="realsense_d435")) == cache.recording_key(
        RecordingSpec(3, 20, width=848, height=480, sensor="realsense_d435"))


def test_a_v2_recording_names_its_generator_and_family(tmp_path: Path) -> None:
    record.record(RecordingSpec(2, 3, noise=False, width=WIDTH, height=HEIGHT, generator="v2"), tmp_path, progress=False)
    room = json.loads((tmp_path / "room.json").read_text())
    assert room["generator"] == "v2" and room["family"] == family_of(2) and room["frames"] == 3
    with np.load(tmp_path / "gt_voxels.npz") as saved:
        np.testing.assert_array_equal(saved["label"], voxelize_room(build_scene(2, "v2"), 0.05)[0])
    poses = plan_trajectory(build_scene(2, "v2"), 3).poses
    frames = list(ScanNetReader(tmp_path))
    assert [f.index for f in frames] == [0, 1, 2]
    np.testing.assert_allclose(frames[2].pose, poses[2], atol=1e-8)


def test_sim_command_refuses_bad_input_in_one_line(tmp_path: Path) -> None:
    from runners.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["sim", "--out", str(tmp_path / "x"), "--", "-3"])
    assert isinstance(result.exception, UserError) and "SEED" in str(result.exception)
    result = runner.invoke(app, ["sim", "1", "--out", str(tmp_path / "x"), "--frames", "0"])
    assert isinstance(result.exception, UserError) and "--frames" in str(result.exception)
    result = runner.invoke(app, ["sim", "1", "--out", str(tmp_path / "x"), "--generator", "v3"])
    assert isinstance(result.exception, UserError) and "--generator" in str(result.exception)
    assert not (tmp_path / "x").exists()
    taken = tmp_path / "taken"
    (taken / "depth").mkdir(parents=True)
    result = runner.invoke(app, ["sim", "1", "--out", str(taken)])
    assert isinstance(result.exception, UserError) and "--overwrite" in str(result.exception)
    a_file = tmp_path / "file"
    a_file.write_text("")
    result = runner.invoke(app, ["sim", "1", "--out", str(a_file)])
    assert isinstance(result.exception, UserError) and "not a folder" in str(result.exception)


def test_a_skip_frame_recording_renders_only_the_frames_asked_for(tmp_path: Path, monkeypatch) -> None:
    from scfusion_ti.sensor.registry import open_source
    from scfusion_ti.sensor.base import ReaderOptions

    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    reader = open_source("sim:4", ReaderOptions(every=7), frames=30, noise=False)
    depth_files = sorted(int(p.stem) for p in (reader.root / "depth").iterdir())
    assert depth_files == [0, 7, 14, 21, 28]
    assert [frame.index for frame in reader] == depth_files
