"""The numpy API (`DepthReconstruction`, README "Python API") on the analytic box room at 160x120: the
same frames through it and through a reader give the same map arrays, uint16 with a scale equals float
metres, unusable input is a one-line UserError that leaves the map as it was, the getters' arrays lie
on the room's surfaces in the world frame, and a closed system (numpy or reader-bound) refuses every
further call while the next system's map stays its own.

Completion is off, or on with a fake completer on a thread worker (synchronous): the worker processes
of the shipped network are the business of tests/test_worker_process.py and the README examples."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from scfusion_ti import DepthReconstruction, SystemClosedError, UserError, open_sequence, reconstruction, write_mesh
from scfusion_ti.config import Config, load_config, replace
from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.labels import FURNITURE
from scfusion_ti.mapping.export import MAP_NPZ_KEYS
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory

WIDTH, HEIGHT, FRAMES = 160, 120, 6
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
VOXEL = 0.05
REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Prediction:
    labels: np.ndarray
    confidence: np.ndarray


class UnknownIsFurniture:
    """A deterministic fake network: FURNITURE wherever the box is unknown, confidence 0.9."""

    def complete(self, submap: np.ndarray) -> Prediction:
        labels = np.where(submap[1] == 1.0, FURNITURE, 0).astype(np.uint8)
        return Prediction(labels, np.full(labels.shape, 0.9, np.float32))


@pytest.fixture(scope="module")
def mapping_only() -> Config:
    return load_config(overrides=["pipeline.completion=false", "map.extent=[12.8, 6.4, 12.8]"])


@pytest.fixture(scope="module")
def sync_completion(mapping_only) -> Config:
    return replace(mapping_only, pipeline={"completion": True, "sync_completion": True})


@pytest.fixture(scope="module")
def room_depth() -> list[tuple[np.ndarray, np.ndarray]]:
    """(uint16 millimetres, camera-to-world) per frame of a sweep through the box room."""
    room = box_room()
    return [(np.round(room.render_depth(pose, K, WIDTH, HEIGHT) * 1000).astype(np.uint16), pose)
            for pose in orbit_trajectory(FRAMES)]


@pytest.fixture(scope="module")
def scannet_folder(tmp_path_factory, room_depth) -> Path:
    """The same frames as a ScanNet export (matrices written to round-trip exactly)."""
    root = tmp_path_factory.mktemp("box_room_scannet")
    for folder in ("depth", "pose", "intrinsic"):
        (root / folder).mkdir()
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = K
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", intrinsic, fmt="%.17g")
    for number, (raw, pose) in enumerate(room_depth):
        assert cv2.imwrite(str(root / "depth" / f"{number}.png"), raw)
        np.savetxt(root / "pose" / f"{number}.txt", pose, fmt="%.17g")
    return root


def numpy_map(config: Config, room_depth, completer=None, **keywords) -> dict[str, np.ndarray]:
    with DepthReconstruction(config, K, WIDTH, HEIGHT, completer=completer, **keywords) as system:
        for raw, pose in room_depth:
            assert system.integrate(raw, None, pose).integrated
        system.finish()
        return system.export()


def assert_same_map(ours: dict[str, np.ndarray], theirs: dict[str, np.ndarray]) -> None:
    assert set(ours) == set(theirs)
    for key in MAP_NPZ_KEYS:
        assert np.array_equal(ours[key], theirs[key]), key


def one_line(error: pytest.ExceptionInfo) -> str:
    message = str(error.value)
    assert message and "\n" not in message, message
    return message


@pytest.mark.parametrize("completion", [False, True], ids=["mapping_only", "sync_fake_completion"])
def test_the_same_frames_through_numpy_and_through_a_reader_give_the_same_map(
    taichi_cpu, mapping_only, sync_completion, room_depth, scannet_folder, completion
) -> None:
    config = sync_completion if completion else mapping_only
    sequence = open_sequence(scannet_folder)
    with reconstruction(config, sequence, UnknownIsFurniture() if completion else None) as system:
        for frame in sequence:
            system.integrate(frame)
        system.finish()
        through_reader = system.export()
    # The ScanNet reader's world is z up with the floor at 0: the same for the arrays.
    through_numpy = numpy_map(config, room_depth, UnknownIsFurniture() if completion else None, up="z",
                              floor_height=0.0)
    assert (through_reader["state"] == 2).sum() > 1000
    assert ((through_reader["label"] > 0).sum() > 1000) == completion
    assert_same_map(through_numpy, through_reader)


def test_uint16_with_a_scale_equals_float_metres_and_safe_types_convert(taichi_cpu, mapping_only, room_depth) -> None:
    frames = room_depth[:3]
    metres = numpy_map(mapping_only, [(raw.astype(np.float32) / np.float32(1000), pose) for raw, pose in frames])
    assert (metres["state"] == 2).sum() > 500
    assert_same_map(numpy_map(mapping_only, frames), metres)  # uint16 at the default 1000 per metre
    assert_same_map(numpy_map(mapping_only, [(raw.astype(np.int32), pose) for raw, pose in frames]), metres)
    # TUM's 5000 per metre: the same depth to within 0.2 mm, in its own units.
    tum = [(np.round(raw.astype(np.float64) * 5).astype(np.uint16), pose) for raw, pose in frames]
    tum_metres = [(raw.astype(np.float32) / np.float32(5000), pose) for raw, pose in tum]
    assert_same_map(numpy_map(mapping_only, tum, depth_scale=5000), numpy_map(mapping_only, tum_metres))
    float64 = [(raw.astype(np.float64) / 1000, pose) for raw, pose in frames]  # converted to float32
    assert_same_map(numpy_map(mapping_only, float64), metres)
    # (fx, fy, cx, cy) is the 3x3 matrix
    with DepthReconstruction(mapping_only, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), WIDTH, HEIGHT) as system:
        for raw, pose in frames:
            system.integrate(raw, K, pose)
        assert_same_map(system.export(), metres)


def bad_calls(raw: np.ndarray, pose: np.ndarray) -> dict[str, tuple]:
    """name -> (depth, intrinsics, camera_to_world), each unusable in one way."""
    nan_pose, inf_pose, scaled_pose = pose.copy(), pose.copy(), pose.copy()
    nan_pose[0, 3] = np.nan
    inf_pose[:] = -np.inf
    scaled_pose[:3, :3] *= 1.5
    skewed = K.copy()
    skewed[0, 1] = 2.0
    zero_focal = K.copy()
    zero_focal[1, 1] = 0.0
    return {
        "bool depth": (raw > 0, None, pose),
        "uint8 depth": (raw.astype(np.uint8), None, pose),
        "complex depth": (raw.astype(np.complex64), None, pose),
        "text depth": (np.full(raw.shape, "1"), None, pose),
        "negative int16 depth": (raw.astype(np.int16) - 40000 // 2, None, pose),
        "int64 too large to convert exactly": (raw.astype(np.int64) + 2**25, None, pose),
        "ragged depth": ([[1.0, 2.0], [3.0]], None, pose),
        "colour image": (np.repeat(raw[..., None], 3, axis=2), None, pose),
        "transposed depth": (raw.T.copy(), None, pose),
        "flat depth": (raw.ravel(), None, pose),
        "NaN pose": (raw, None, nan_pose),
        "inf pose": (raw, None, inf_pose),
        "scaled pose": (raw, None, scaled_pose),
        "3x4 pose": (raw, None, pose[:3]),
        "text pose": (raw, None, "identity"),
        "skewed intrinsics": (raw, skewed, pose),
        "zero focal length": (raw, zero_focal, pose),
        "NaN intrinsics": (raw, (np.nan, 100.0, 80.0, 60.0), pose),
        "five intrinsics": (raw, (100.0, 100.0, 80.0, 60.0, 1.0), pose),
    }


def test_unusable_input_is_a_one_line_error_and_leaves_the_map_as_it_was(taichi_cpu, mapping_only, room_depth) -> None:
    (raw, pose), (next_raw, next_pose) = room_depth[:2]
    with DepthReconstruction(mapping_only, K, WIDTH, HEIGHT) as system:
        for name, call in bad_calls(raw, pose).items():  # before any frame: nothing is placed either
            with pytest.raises(UserError) as error:
                system.integrate(*call)
            one_line(error)
            assert system.scfusion is None, name
        system.integrate(raw, None, pose)
        before = system.export()
        messages = {}
        for name, call in bad_calls(next_raw, next_pose).items():
            with pytest.raises(UserError) as error:
                system.integrate(*call)
            messages[name] = one_line(error)
        assert (system.frames_integrated, system.frames_rejected, system.scfusion.map.frame_count) == (1, 0, 1)
        assert_same_map(system.export(), before)
        assert system.integrate(next_raw, None, next_pose).integrated  # the stream goes on
    assert "uint8" in messages["uint8 depth"] and "uint16" in messages["uint8 depth"]
    assert "negative" in messages["negative int16 depth"]
    assert "(120, 160, 3)" in messages["colour image"] and "160x120" in messages["colour image"]
    assert messages["NaN pose"] == "camera_to_world: pose contains NaN"
    assert "rigid" in messages["scaled pose"] and "(3, 4)" in messages["3x4 pose"]
    assert "skew" in messages["skewed intrinsics"] and "focal" in messages["zero focal length"]


def test_bad_settings_are_one_line_errors_when_made(taichi_cpu, mapping_only) -> None:
    for keywords in ({"depth_scale": 0}, {"depth_scale": float("nan")}, {"up": "sideways"},
                     {"floor_height": float("inf")}):
        with pytest.raises(UserError) as error:
            DepthReconstruction(mapping_only, K, WIDTH, HEIGHT, **keywords)
        one_line(error)
    for size in ((0, HEIGHT), (WIDTH, 12.5), (True, HEIGHT)):
        with pytest.raises(UserError) as error:
            DepthReconstruction(mapping_only, K, *size)
        one_line(error)


def test_the_getters_give_world_frame_arrays_on_the_room_surfaces(taichi_cpu, mapping_only, room_depth,
                                                                  tmp_path: Path) -> None:
    room = box_room()
    with DepthReconstruction(mapping_only, K, WIDTH, HEIGHT) as system:
        assert len(system.occupied_voxels()) == 0 and len(system.mesh().faces) == 0  # before any frame
        with pytest.raises(UserError):
            system.export()
        for raw, pose in room_depth:  # up "auto", from the first camera: the room's z
            system.integrate(raw, None, pose)
        voxels = system.occupied_voxels()
        mesh = system.mesh()
        as_trimesh = system.to_trimesh()
        arrays = system.export()
        paths = {suffix: system.write_mesh(tmp_path / f"room{suffix}") for suffix in (".ply", ".obj", ".glb")}
        with pytest.raises(UserError) as error:
            system.write_mesh(tmp_path / "room.stl")
        assert ".glb" in one_line(error)
    # Voxels: in the room's solids or within a voxel of them, in the world frame (z up).
    assert voxels.centres.shape == (len(voxels), 3) and (arrays["state"] == 2).sum() == len(voxels) > 1000
    assert np.mean(room.distance_to_solid(voxels.centres) <= VOXEL) > 0.99
    assert np.all(voxels.observed) and np.all(voxels.occupancy >= 0.5)
    assert voxels.labels.dtype == np.uint8 and not voxels.labels.any() and not voxels.confidences.any()
    # Mesh: on the true surface, labels and colours per vertex.
    assert len(mesh.faces) > 1000 and mesh.faces.max() < len(mesh.vertices)
    # (A few vertices stand off an edge seen at a grazing angle, where the occupied band behind it meets
    # observed free space: 4.5% beyond one voxel here, 0.6% beyond three.)
    distance = room.surface_distance(mesh.vertices)
    assert np.mean(distance <= VOXEL) > 0.94 and np.mean(distance <= 3 * VOXEL) > 0.99
    assert mesh.labels.shape == (len(mesh.vertices),) and mesh.colours.shape == (len(mesh.vertices), 3)
    assert isinstance(as_trimesh, trimesh.Trimesh)
    assert np.array_equal(as_trimesh.vertices, mesh.vertices) and np.array_equal(as_trimesh.faces, mesh.faces)
    assert np.array_equal(as_trimesh.vertex_attributes["label"], mesh.labels)
    assert np.array_equal(as_trimesh.visual.vertex_colors[:, :3], mesh.colours)
    # Files: PLY is the Python API's write_mesh (our writer), OBJ and GLB come from trimesh.
    assert paths[".ply"].read_bytes() == write_mesh(arrays, tmp_path / "api.ply").read_bytes()
    assert b"world frame" in paths[".ply"].read_bytes()[:500]
    for suffix in (".obj", ".glb"):
        loaded = trimesh.load(paths[suffix], force="mesh", process=False)
        assert len(loaded.faces) == len(mesh.faces), suffix
        assert np.allclose(np.sort(loaded.vertices, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-5), suffix


def test_labels_and_confidences_come_with_completion(taichi_cpu, sync_completion, room_depth) -> None:
    with DepthReconstruction(sync_completion, K, WIDTH, HEIGHT, up="z", floor_height=0.0,
                             completer=UnknownIsFurniture()) as system:
        for raw, pose in room_depth:
            system.integrate(raw, None, pose)
        system.finish()
        voxels, mesh = system.occupied_voxels(), system.mesh()
        status = system.completion_status
    assert status.ok and status.submaps_completed > 0
    labelled = voxels.labels > 0
    assert (voxels.labels == FURNITURE).sum() > 1000 and np.all(voxels.labels[labelled] == FURNITURE)
    assert np.all((voxels.confidences > 0) == labelled) and np.all(voxels.confidences <= 1)
    assert (~voxels.observed).sum() > 0 and np.all(labelled[~voxels.observed])  # filled in by completion
    assert (mesh.labels == FURNITURE).any()


def test_to_open3d_without_open3d_says_what_to_install(taichi_cpu, mapping_only, room_depth, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "open3d", None)  # as if open3d were not installed
    raw, pose = room_depth[0]
    with DepthReconstruction(mapping_only, K, WIDTH, HEIGHT) as system:
        system.integrate(raw, None, pose)
        with pytest.raises(UserError) as error:
            system.to_open3d()
    assert "open3d" in one_line(error) and "[bench]" in str(error.value)


def test_to_open3d_gives_the_mesh(taichi_cpu, mapping_only, room_depth) -> None:
    open3d = pytest.importorskip("open3d")
    raw, pose = room_depth[0]
    with DepthReconstruction(mapping_only, K, WIDTH, HEIGHT) as system:
        system.integrate(raw, None, pose)
        mesh, converted = system.mesh(), system.to_open3d()
    assert isinstance(converted, open3d.geometry.TriangleMesh)
    assert np.array_equal(np.asarray(converted.triangles), mesh.faces)
    assert np.allclose(np.asarray(converted.vertex_colors) * 255, mesh.colours)


def test_a_closed_reader_system_refuses_every_call_and_never_reaches_the_next_map(
    taichi_cpu, mapping_only, scannet_folder
) -> None:
    sequence = open_sequence(scannet_folder)
    frames = list(sequence)
    with reconstruction(mapping_only, sequence) as system:
        for frame in frames[:3]:
            system.integrate(frame)
        own = system.export()
    with reconstruction(mapping_only, sequence) as second:  # takes the map the first gave back
        second.integrate(frames[4])
        live = second.export()
        calls = {
            "export": system.export, "integrate": lambda: system.integrate(frames[5]), "map": lambda: system.map,
            "finish": system.finish, "warm_up": lambda: system.warm_up(WIDTH, HEIGHT, K, frames[0].pose),
            "completion_counts": system.completion_counts, "queue_length": lambda: system.queue_length,
            "resume_state": system.resume_state, "stop_worker": system.stop_worker,
            "set_observer": lambda: system.set_observer(None), "__enter__": system.__enter__,
        }
        for name, call in calls.items():
            with pytest.raises(SystemClosedError) as error:
                call()
            assert f"SCFusion.{name}:" in one_line(error) and "closed" in str(error.value)
            assert isinstance(error.value, UserError) and isinstance(error.value, RuntimeError)
        system.close()  # a second close does nothing
        assert_same_map(second.export(), live)
        assert (second.map.frame_count, second.frames_integrated) == (1, 1)
    # The plain counters stay readable after the block.
    assert (system.frames_integrated, system.mapping_only) == (3, True)
    assert (own["state"] == 2).sum() != (live["state"] == 2).sum()


def test_a_closed_numpy_system_refuses_every_call_and_never_reaches_the_next_map(
    taichi_cpu, mapping_only, room_depth, tmp_path: Path
) -> None:
    (raw, pose), (other_raw, other_pose) = room_depth[0], room_depth[3]
    with DepthReconstruction(mapping_only, K, WIDTH, HEIGHT) as system:
        system.integrate(raw, None, pose)
    with DepthReconstruction(mapping_only, K, WIDTH, HEIGHT) as second:
        second.integrate(other_raw, None, other_pose)
        live = second.export()
        calls = {
            "integrate": lambda: system.integrate(raw, None, pose), "export": system.export,
            "occupied_voxels": system.occupied_voxels, "mesh": system.mesh, "to_trimesh": system.to_trimesh,
            "to_open3d": system.to_open3d, "write_mesh": lambda: system.write_mesh(tmp_path / "old.ply"),
            "finish": system.finish, "__enter__": system.__enter__,
        }
        for name, call in calls.items():
            with pytest.raises(SystemClosedError) as error:
                call()
            assert f"DepthReconstruction.{name}:" in one_line(error)
        with pytest.raises(SystemClosedError):
            system.scfusion.export()
        assert_same_map(second.export(), live)
    assert system.frames_integrated == 1 and not (tmp_path / "old.ply").exists()


def test_the_new_names_load_lazily() -> None:
    script = ("import sys\n"
              "from scfusion_ti import DepthReconstruction, LabelledMesh, OccupiedVoxels, SystemClosedError\n"
              "assert 'taichi' not in sys.modules and 'torch' not in sys.modules\n"
              "assert issubclass(SystemClosedError, RuntimeError)\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
