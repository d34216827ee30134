"""The simulator's sensor models (sim_sensor/sensors.py): each noise model against its published
formula, the D435's invalid band and stereo shadows, the ideal sensor, seeding, the registry and
its errors, the default sensor being exactly the Kinect of before, and one small rendering."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.registry import open_source
from sim_sensor import cache
from sim_sensor.noise import KinectNoise
from sim_sensor.recording_spec import RecordingSpec
from sim_sensor.sensors import DEFAULT_SENSOR, SENSORS, RealSenseD435, sensor_model
from sim_sensor.source import register as register_sim_source

register_sim_source()  # the `sim:SEED` scheme, as runners/__init__.py does for the CLI

REPO_ROOT = Path(__file__).resolve().parents[1]
D435_FOCAL_848 = 424 / math.tan(math.radians(87.0) / 2)  # 446.8 px: 87 deg across 848 pixels

# Each noisy model's axial standard deviation (m) at z (m) as its source states it (the test's
# own copy of the formulas, so a change of the model's constants shows here).
PUBLISHED_SIGMA = {
    "kinect_v1": lambda z: 0.0012 + 0.0019 * (z - 0.4) ** 2,  # Nguyen et al. 2012
    "realsense_d435": lambda z: z**2 * 0.08 / (D435_FOCAL_848 * 0.050),  # Intel: z^2 subpixel / (f b), at 848 wide
    "azure_kinect_nfov": lambda z: 0.0017 * z,  # linear, within the specification's <= 17 mm
}


def _flat(sensor_name: str, z: float) -> np.ndarray:
    width, height = SENSORS[sensor_name].size
    return np.full((height, width), z, np.float32)


@pytest.mark.parametrize("name", sorted(PUBLISHED_SIGMA))
@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_noise_on_a_flat_wall_follows_the_published_sigma(name: str, z: float) -> None:
    model = sensor_model(name)
    expected = PUBLISHED_SIGMA[name](z)
    assert model.sigma(z) == pytest.approx(expected, rel=1e-6)
    noisy = model.apply(_flat(name, z), np.random.default_rng(10))
    read = noisy[noisy > 0]
    assert read.size > 0.95 * noisy.size  # only holes, specks and the D435's band are lost
    assert np.std(read - z) == pytest.approx(expected, rel=0.2)
    assert abs(float(np.mean(read - z))) < 0.1 * expected  # unbiased


@pytest.mark.parametrize("z", [0.5, 1.0, 2.0, 3.0])
@pytest.mark.parametrize("width", [848, 640])
def test_d435_invalid_band_is_f_b_over_z_columns_at_the_left(z: float, width: int) -> None:
    # Only what the right imager cannot see is lost here (no holes, no specks): a point of column
    # u appears f*b/z further left in the right image, so columns u < f*b/z are lost.
    model = RealSenseD435(hole_seeds=0.0, speckle=0.0)
    focal = (width / 2) / math.tan(math.radians(87.0) / 2)
    band = math.ceil(focal * 0.050 / z)
    noisy = model.apply(np.full((48, width), z, np.float32), np.random.default_rng(0))
    lost_columns = np.flatnonzero((noisy == 0).all(axis=0))
    np.testing.assert_array_equal(lost_columns, np.arange(band))
    assert np.all(noisy[:, band:] > 0)
    assert model.disparity(z, width) == pytest.approx(focal * 0.050 / z)


def test_d435_loses_the_stereo_shadow_left_of_a_nearer_object() -> None:
    # Background at 3 m, a box at 1 m from column 400 on: the right imager, 50 mm to the right,
    # sees the box shifted f*b*(1/1 - 1/3) pixels further left than the background behind it.
    model = RealSenseD435(hole_seeds=0.0, speckle=0.0)
    depth = np.full((32, 848), 3.0, np.float32)
    depth[:, 400:] = 1.0
    noisy = model.apply(depth, np.random.default_rng(1))
    shadow = D435_FOCAL_848 * 0.050 * (1 / 1.0 - 1 / 3.0)  # 14.9 px
    columns = np.arange(848)
    expected = (columns < D435_FOCAL_848 * 0.050 / 3.0) | ((columns > 400 - shadow) & (columns < 400))
    np.testing.assert_array_equal((noisy == 0).all(axis=0), expected)
    assert np.all((noisy == 0).any(axis=0) == expected)


def test_the_default_d435_still_loses_its_band_and_keeps_the_rest() -> None:
    noisy = sensor_model("realsense_d435").apply(_flat("realsense_d435", 1.0), np.random.default_rng(2))
    band = math.ceil(D435_FOCAL_848 * 0.050 / 1.0)  # 23 columns
    assert np.all(noisy[:, :band] == 0)
    assert (noisy[:, band:] == 0).mean() < 0.01  # holes and specks only


@pytest.mark.parametrize("name, near, far", [("realsense_d435", 0.3, 10.0), ("azure_kinect_nfov", 0.5, 3.86)])
def test_readings_outside_the_working_range_are_lost(name: str, near: float, far: float) -> None:
    depth = np.zeros((64, 640), np.float32)  # apart, so that no edge mixes the two depths
    depth[:20], depth[30:50] = near - 0.05, 1.5 * far  # 1.5 far: 6 sigma beyond the D435's far end
    assert np.all(sensor_model(name).apply(depth, np.random.default_rng(3)) == 0)


def test_azure_edges_drop_out_or_fly_between_the_two_sides() -> None:
    depth = np.full((100, 640), 3.0, np.float32)
    depth[:, 320:] = 1.5
    noisy = sensor_model("azure_kinect_nfov").apply(depth, np.random.default_rng(4))
    edge, flat = noisy[:, 318:322], noisy[:, 20:300]
    assert 0.3 < (edge == 0).mean() < 0.7  # half the edge pixels invalidated
    mixed = edge[(edge > 1.6) & (edge < 2.9)]  # neither side, beyond any noise: flying pixels
    assert 0.05 * edge.size < mixed.size < 0.4 * edge.size
    assert (flat == 0).mean() < 0.01


def test_ideal_returns_the_depth_unchanged() -> None:
    depth = np.random.default_rng(5).uniform(0.1, 15.0, (120, 160)).astype(np.float32)
    depth[:10] = 0.0
    read = sensor_model("ideal").apply(depth, np.random.default_rng(6))
    assert read.dtype == np.float32 and read is not depth
    np.testing.assert_array_equal(read, depth)
    assert sensor_model("ideal").sigma(2.0) == 0.0


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_seeded_apply_is_reproducible(name: str) -> None:
    model = sensor_model(name)
    depth = np.random.default_rng(7).uniform(0.6, 3.5, (model.height, model.width)).astype(np.float32)
    first, again = (model.apply(depth, np.random.default_rng(8)) for _ in range(2))
    assert first.dtype == np.float32 and first.shape == depth.shape
    np.testing.assert_array_equal(first, again)
    if name != "ideal":
        assert not np.array_equal(first, model.apply(depth, np.random.default_rng(9)))


def test_kinect_v1_is_exactly_the_kinect_noise_and_scannet_camera_of_before() -> None:
    depth = np.random.default_rng(11).uniform(0.3, 7.0, (480, 640)).astype(np.float32)
    depth[:, 300:] *= 0.5  # a depth step: edge dropouts too
    kinect = sensor_model("kinect_v1")
    np.testing.assert_array_equal(kinect.apply(depth, np.random.default_rng(12)),
                                  KinectNoise().apply(depth, np.random.default_rng(12)))
    assert DEFAULT_SENSOR == "kinect_v1" and kinect.size == (640, 480) and kinect.rates == (30,)
    np.testing.assert_allclose(kinect.intrinsics(), [[577.87, 0, 319.5], [0, 577.87, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(kinect.intrinsics(160, 120), [[577.87 / 4, 0, 79.5], [0, 577.87 / 4, 59.5], [0, 0, 1]])


def test_the_registry_names_four_sensors_with_their_cameras() -> None:
    assert list(SENSORS) == ["kinect_v1", "realsense_d435", "azure_kinect_nfov", "ideal"]
    assert all(model.name == name for name, model in SENSORS.items())
    d435, azure = SENSORS["realsense_d435"], SENSORS["azure_kinect_nfov"]
    assert d435.size == (848, 480) and {(640, 480), (1280, 720)} <= set(d435.modes)
    assert {30, 60, 90} <= set(d435.rates) and d435.depth_range == (0.3, 10.0)
    focal_1280 = 640 / math.tan(math.radians(43.5))
    np.testing.assert_allclose(d435.intrinsics(1280, 720), [[focal_1280, 0, 639.5], [0, focal_1280, 359.5], [0, 0, 1]])
    assert azure.size == (640, 576) and 30 in azure.rates and azure.depth_range == (0.5, 3.86)
    fx, fy = 320 / math.tan(math.radians(37.5)), 288 / math.tan(math.radians(32.5))  # 75 x 65 deg
    np.testing.assert_allclose(azure.intrinsics(), [[fx, 0, 319.5], [0, fy, 287.5], [0, 0, 1]])
    np.testing.assert_allclose(SENSORS["ideal"].intrinsics(), SENSORS["kinect_v1"].intrinsics())


def test_an_unknown_sensor_is_a_one_line_error_naming_the_known_ones(tmp_path: Path) -> None:
    known = "known: kinect_v1, realsense_d435, azure_kinect_nfov, ideal"
    with pytest.raises(UserError, match=f"unknown sensor 'kinect_v3' \\({known}\\)"):
        sensor_model("kinect_v3")
    with pytest.raises(UserError, match="^sim:1: unknown sensor"):
        open_source("sim:1", ReaderOptions(), frames=2, sensor="kinect_v3")
    with pytest.raises(UserError, match="^sim:1: unknown sensor"):
        cache.recording_for(RecordingSpec(1, 2, sensor="kinect_v3"))
    result = subprocess.run(
        [sys.executable, "-m", "runners.cli", "sim", "1", "--out", str(tmp_path / "x"), "--sensor", "kinect_v3"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 2 and result.stderr.splitlines() == [f"error: --sensor: unknown sensor 'kinect_v3' ({known})"]
    assert not (tmp_path / "x").exists()


def test_run_takes_sensor_for_sim_sources_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from runners import run_cmd
    from runners.cli import app

    runner = CliRunner()
    folder = tmp_path / "scan"
    folder.mkdir()
    result = runner.invoke(app, ["run", str(folder), "--sensor", "realsense_d435", "--out", str(tmp_path / "r")])
    assert isinstance(result.exception, UserError) and str(result.exception) == "--sensor applies to sim: sources only"
    result = runner.invoke(app, ["run", "sim:2", "--sensor", "nope", "--out", str(tmp_path / "r")])
    assert isinstance(result.exception, UserError) and str(result.exception).startswith("--sensor: unknown sensor 'nope'")
    opened: list[dict] = []

    def fake_open_source(source: str, options: ReaderOptions, **scheme_options: object) -> None:
        opened.append(scheme_options)
        raise UserError("opened")  # stop before the run: the options are what matters

    monkeypatch.setattr(run_cmd, "open_source", fake_open_source)
    for more in (["--sensor", "azure_kinect_nfov"], []):
        result = runner.invoke(app, ["run", "sim:2", *more, "--out", str(tmp_path / "r")])
        assert str(result.exception) == "opened"
    assert opened == [{"frames": 900, "sensor": "azure_kinect_nfov"}, {"frames": 900}]
    assert not (tmp_path / "r").exists()


def test_cache_keys_name_only_non_default_sensors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480)) == "v1_room3_20f_noisy_640x480"  # as before sensors
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, sensor="kinect_v1")) == "v1_room3_20f_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, True, 848, 480, sensor="realsense_d435")) == \
        "v1_realsense_d435_room3_20f_noisy_848x480"
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, sensor="ideal")) != \
        cache.recording_key(RecordingSpec(3, 20, True, 640, 480))
    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    recorded: list[RecordingSpec] = []

    def fake_record(spec: RecordingSpec, out: Path, **options: object) -> None:
        recorded.append(spec)
        (Path(out) / "room.json").write_text("{}")

    monkeypatch.setattr(cache, "record", fake_record)
    # A folder cached before sensors existed is found for the default sensor: nothing re-rendered.
    old = tmp_path / "sim" / "v1_room5_20f_noisy_640x480"
    old.mkdir(parents=True)
    (old / "room.json").write_text("{}")
    assert cache.recording_for(RecordingSpec(5, 20)) == old and cache.recording_for(RecordingSpec(5, 20, sensor="kinect_v1")) == old
    assert recorded == []
    d435 = cache.recording_for(RecordingSpec(5, 20, sensor="realsense_d435"))  # at its default resolution
    assert d435.name == "v1_realsense_d435_room5_20f_noisy_848x480"
    assert recorded == [RecordingSpec(5, frames=20, noise=True, width=848, height=480, every=1, generator="v1",
                                      sensor="realsense_d435", speed=1.0)]


def test_a_d435_sim_source_renders_at_its_resolution_with_its_intrinsics(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("SCFUSION_CACHE", str(tmp_path))
    reader = open_source("sim:4", ReaderOptions(), frames=2, sensor="realsense_d435")
    assert reader.root.name == "v1_realsense_d435_room4_2f_noisy_848x480"
    expected = np.array([[D435_FOCAL_848, 0, 423.5], [0, D435_FOCAL_848, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(reader.intrinsics, expected, atol=1e-4)
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 1]
    for frame in frames:
        assert frame.depth.shape == (480, 848)
        np.testing.assert_allclose(frame.intrinsics, expected, atol=1e-4)
        assert np.all(frame.depth[:, 0] == 0)  # column 0 is in the invalid band at any depth
        assert (frame.depth > 0).mean() > 0.8
    room = json.loads((reader.root / "room.json").read_text())
    assert room["sensor"] == "realsense_d435" and (room["width"], room["height"]) == (848, 480)
    np.testing.assert_allclose(room["intrinsics"], expected)
