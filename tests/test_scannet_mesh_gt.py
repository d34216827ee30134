"""Ground truth from a ScanNet labelled mesh (evaluation/scannet_mesh.py, `eval-scene --scannet-gt`):
the box room's faces written as a PLY with NYU40 ids per vertex, as ScanNet's
`_vh_clean_2.labels.ply` are, voxelize to exactly the voxels an analytic computation says each
axis-aligned face crosses, labelled by the NYU40 table; and eval-scene scores a run against it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scannet_mesh import read_labelled_mesh, scannet_ground_truth
from scfusion_ti.labels import CEILING, FLOOR, NYU40, TABLE, WALL, from_nyu40_ids
from scfusion_ti.testing.analytic_room import box_room
from test_run_command import write_room_sequence

VOXEL = 0.05
NYU_WALL, NYU_FLOOR, NYU_CEILING, NYU_TABLE = 1, 2, 22, 7


def box_faces(low: np.ndarray, high: np.ndarray, skip_bottom: bool = False):
    """The six axis-aligned rectangles of a box as (axis, coordinate, low corner, high corner, side)."""
    for axis in range(3):
        for side, coordinate in (("low", low[axis]), ("high", high[axis])):
            if skip_bottom and axis == 2 and side == "low":
                continue
            yield axis, coordinate, low, high, side


def rectangle_triangles(axis: int, coordinate: float, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    u, v = [a for a in range(3) if a != axis]
    corners = []
    for a, b in ((low[u], low[v]), (high[u], low[v]), (high[u], high[v]), (low[u], high[v])):
        point = np.zeros(3)
        point[axis], point[u], point[v] = coordinate, a, b
        corners.append(point)
    return np.array([[corners[0], corners[1], corners[2]], [corners[0], corners[2], corners[3]]])


# The room moved off the voxel grid (some of its faces lie on multiples of 5 cm, where a voxel
# boundary would make "which layer" a matter of rounding), and rounded to float32 as the PLY stores it.
OFFSET = np.array([0.0123, 0.0171, 0.0137])


def _stored(values: np.ndarray) -> np.ndarray:
    return (np.asarray(values, np.float64) + OFFSET).astype(np.float32).astype(np.float64)


def room_rectangles() -> list[tuple[int, float, np.ndarray, np.ndarray, int]]:
    """(axis, coordinate, low, high, NYU40 id) of the room's shell and its table, moved by OFFSET."""
    room = box_room()
    shell = []
    for axis, coordinate, low, high, side in box_faces(_stored(room.interior.low), _stored(room.interior.high)):
        nyu = NYU_WALL if axis < 2 else (NYU_FLOOR if side == "low" else NYU_CEILING)
        shell.append((axis, coordinate, low, high, nyu))
    table = room.objects[0]
    shell += [(axis, c, lo, hi, NYU_TABLE)
              for axis, c, lo, hi, _ in box_faces(_stored(table.low), _stored(table.high), skip_bottom=True)]
    return shell


def write_labelled_ply(path: Path, rectangles) -> None:
    """Binary PLY like ScanNet's: x y z float, red green blue alpha uchar, label ushort; triangle faces."""
    triangles = [(rectangle_triangles(axis, c, lo, hi), nyu) for axis, c, lo, hi, nyu in rectangles]
    vertices = np.concatenate([t.reshape(-1, 3) for t, _ in triangles])
    labels = np.concatenate([np.full(6, nyu) for _, nyu in triangles])
    table = np.zeros(len(vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                           ("blue", "u1"), ("alpha", "u1"), ("label", "<u2")])
    table["x"], table["y"], table["z"] = vertices.T
    table["label"] = labels
    faces = np.zeros(len(vertices) // 3, dtype=[("count", "u1"), ("indices", "<i4", (3,))])
    faces["count"] = 3
    faces["indices"] = np.arange(len(vertices)).reshape(-1, 3)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    header += [f"property {kind} {name}" for name, kind in (("x", "float"), ("y", "float"), ("z", "float"),
               ("red", "uchar"), ("green", "uchar"), ("blue", "uchar"), ("alpha", "uchar"), ("label", "ushort"))]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode() + table.tobytes() + faces.tobytes())


@pytest.fixture(scope="module")
def labelled_mesh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scannet") / "scene_vh_clean_2.labels.ply"
    write_labelled_ply(path, room_rectangles())
    return path


def crossed_voxels(axis: int, coordinate: float, low: np.ndarray, high: np.ndarray, origin: np.ndarray):
    """The voxels an axis-aligned rectangle crosses, by hand: one layer along its normal (the one
    whose half-open range holds the plane), every voxel its extent overlaps along the other two."""
    ranges = []
    for a in range(3):
        if a == axis:
            index = int(np.floor((coordinate - origin[a]) / VOXEL))
            ranges.append(range(index, index + 1))
        else:
            first = int(np.floor((low[a] - origin[a]) / VOXEL))
            last = int(np.floor((high[a] - origin[a]) / VOXEL))
            ranges.append(range(first, last + 1))
    return {(i, j, k) for i in ranges[0] for j in ranges[1] for k in ranges[2]}


def test_the_labelled_mesh_voxelizes_to_the_voxels_its_faces_cross(labelled_mesh: Path) -> None:
    vertices, faces, nyu40 = read_labelled_mesh(labelled_mesh)
    assert len(faces) == 2 * len(room_rectangles()) and set(np.unique(nyu40)) == {1, 2, 7, 22}
    grid = scannet_ground_truth(labelled_mesh, VOXEL)
    expected: dict[tuple[int, int, int], set[int]] = {}
    for axis, coordinate, low, high, nyu in room_rectangles():
        for cell in crossed_voxels(axis, coordinate, low, high, grid.origin):
            expected.setdefault(cell, set()).add(int(from_nyu40_ids(np.array([nyu]))[0]))
    got = {tuple(cell) for cell in np.argwhere(grid.label > 0)}
    assert got == set(expected)
    for cell, classes in expected.items():
        assert grid.label[cell] in classes  # voxels on two faces take either's label
    single = {cell: next(iter(classes)) for cell, classes in expected.items() if len(classes) == 1}
    counts = {name: sum(1 for label in single.values() if label == ours)
              for name, ours in (("floor", FLOOR), ("ceiling", CEILING), ("wall", WALL), ("table", TABLE))}
    assert min(counts.values()) > 100, counts


def test_the_nyu40_table_maps_every_id() -> None:
    ids = np.arange(0, 42)
    ours = from_nyu40_ids(ids)
    assert ours[0] == 0 and ours[41] == 0 and all(ours[i] == NYU40[i][1] for i in range(1, 41))
    assert (ours[1:41] > 0).all()  # every NYU40 class is one of ours


def test_a_mesh_without_labels_is_a_one_line_error(tmp_path: Path) -> None:
    path = tmp_path / "plain.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(UserError, match="vertex 'label' property") as caught:
        read_labelled_mesh(path)
    assert "\n" not in str(caught.value) and str(path) in str(caught.value)
    with pytest.raises(UserError, match="not found"):
        read_labelled_mesh(tmp_path / "missing.ply")


def test_eval_scene_scores_a_run_against_the_mesh(taichi_cpu, labelled_mesh: Path, tmp_path: Path) -> None:
    sequence = write_room_sequence(tmp_path / "scan", frames=4)
    out = tmp_path / "run"
    runner = CliRunner()
    done = runner.invoke(app, ["run", str(sequence), "--no-completion", "--out", str(out), "--no-progress"])
    assert done.exit_code == 0, done.output
    scored = runner.invoke(app, ["eval-scene", str(out), "--scannet-gt", str(labelled_mesh), "--out",
                                 str(tmp_path / "scores.json")])
    assert scored.exit_code == 0, scored.output
    scores = json.loads((tmp_path / "scores.json").read_text())
    geometry = scores["geometric"]["all"]
    # Mapping only, 4 frames: the map's occupied band (a few voxels thick) lies on the mesh surface
    # (22 % precision here; a map in the wrong frame would score about 0) and covers the part in view
    # (9 % of the room's surface); it labels nothing.
    assert geometry["Precision"] > 0.15 and geometry["Recall"] > 0.05
    assert scores["mean_iou"]["surface"] == 0.0
    wrong = runner.invoke(app, ["eval-scene", str(out), str(out / "gt_voxels.npz"), "--scannet-gt", str(labelled_mesh)])
    assert wrong.exit_code == 1 and "not both" in str(wrong.exception)
