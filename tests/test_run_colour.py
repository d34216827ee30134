"""`scfusion run --colour rgb|class` end to end: a recording with colour images colours mesh.ply and
points.ply from them (the box room's walls painted one colour, its floor another: the vertex colours
follow the room's geometry), one without says so and keeps class colours, and --help lists the option."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from scfusion_ti.labels import colorize
from test_run_command import HEIGHT, WIDTH, run_mapping_only, scfusion_process, write_room_sequence
from sequence_builders import add_scannet_colour
from scfusion_ti.sensor.registry import open_source

WALL, FLOOR = (220, 40, 30), (30, 60, 200)


@pytest.fixture(scope="module")
def coloured_room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The box room as a ScanNet export with colour images of the depth size (no intrinsic_color.txt:
    the depth camera's), each pixel FLOOR where it sees the floor (world z below 1 cm), else WALL."""
    root = write_room_sequence(tmp_path_factory.mktemp("coloured") / "scan")
    images = {}
    for frame in open_source(root):
        rows, columns = np.mgrid[0:HEIGHT, 0:WIDTH]
        rays = np.linalg.inv(frame.intrinsics) @ np.stack([columns.ravel(), rows.ravel(), np.ones(rows.size)])
        points = frame.pose[:3, :3] @ (rays * frame.depth.ravel()) + frame.pose[:3, 3:4]
        floor = (points[2] < 0.01).reshape(HEIGHT, WIDTH) & (frame.depth > 0)
        images[frame.index] = np.where(floor[..., None], FLOOR, WALL).astype(np.uint8)
    add_scannet_colour(root, images, suffix=".png")
    return root


def ply_colours(path: Path) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(path, process=False)
    return np.asarray(mesh.vertices), np.asarray(mesh.visual.vertex_colors)[:, :3]


@pytest.mark.slow
def test_colour_rgb_paints_the_mesh_from_the_colour_images(coloured_room: Path, tmp_path: Path) -> None:
    done = run_mapping_only(coloured_room, tmp_path / "rgb", "--colour", "rgb")
    assert "colour: 10 of 10 integrated frames coloured the map from RGB" in done.stdout
    summary = (tmp_path / "rgb" / "summary.md").read_text()
    assert "- colour: 10 of 10" in summary and "colour integration" in summary
    with np.load(tmp_path / "rgb" / "map.npz") as arrays:
        assert arrays["colour"].shape == (*arrays["state"].shape, 3)
        assert (arrays["colour_weight"] > 0).sum() > 1000
    # The mesh's floor vertices lie on the floor plane (wall vertices start half a voxel up); the
    # occupied voxel centres of the floor lie below it. Where floor and walls meet, voxels near both
    # take either colour (or a blend): the floor is checked away from the walls.
    for name, on_floor in (("mesh.ply", lambda z: np.abs(z) < 0.01), ("points.ply", lambda z: z < 0)):
        vertices, colours = ply_colours(tmp_path / "rgb" / name)
        low, high = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
        inner = np.all((vertices[:, :2] > low + 0.3) & (vertices[:, :2] < high - 0.3), axis=1)
        floor = on_floor(vertices[:, 2]) & inner
        walls = vertices[:, 2] > 0.3
        assert floor.sum() > 20 and walls.sum() > 50
        for side, colour in ((floor, FLOOR), (walls, WALL)):
            share = np.all(colours[side] == colour, axis=1).mean()
            assert share > 0.9, f"{name}: {share:.2f} of the vertices there have the colour painted there"
    # The same recording without --colour: class colours (mapping only: no labels, the grey of label 0).
    run_mapping_only(coloured_room, tmp_path / "class")
    _, colours = ply_colours(tmp_path / "class" / "mesh.ply")
    assert not np.any(np.all(colours == WALL, axis=1))
    with np.load(tmp_path / "class" / "map.npz") as arrays:
        assert "colour" not in arrays.files


@pytest.mark.slow
def test_colour_rgb_on_a_recording_without_colour_warns_and_keeps_class_colours(tmp_path: Path) -> None:
    plain = write_room_sequence(tmp_path / "plain", frames=3)
    done = run_mapping_only(plain, tmp_path / "out", "--colour", "rgb")
    assert "no colour folder" in done.stderr and "class colours" in done.stderr
    assert "output.colour is rgb, but" in (tmp_path / "out" / "summary.md").read_text()
    _, colours = ply_colours(tmp_path / "out" / "mesh.ply")
    grey = colorize(np.zeros(1, np.uint8))  # mapping only: every vertex unlabelled
    assert len(colours) and np.all((colours == grey) | (colours == 128))


def test_run_help_lists_the_colour_option() -> None:
    done = scfusion_process("run", "--help")
    assert done.returncode == 0 and "--colour" in done.stdout and "rgb" in done.stdout


def test_a_bad_colour_value_is_a_one_line_error(tmp_path: Path) -> None:
    done = scfusion_process("run", "sim:0", "--colour", "sepia", "--out", str(tmp_path / "x"))
    assert done.returncode == 2 and "Traceback" not in done.stderr and "--colour" in done.stderr


def test_the_python_api_reads_and_writes_colour(coloured_room: Path, tmp_path: Path) -> None:
    from scfusion_ti import load_config, open_sequence, reconstruction, write_mesh

    sequence = open_sequence(coloured_room, colour=True, frames=4)
    config = load_config(overrides=["pipeline.completion=false", "output.colour=rgb"])
    with reconstruction(config, sequence) as system:
        for frame in sequence:
            assert frame.colour is not None and frame.colour.rgb.shape == (HEIGHT, WIDTH, 3)
            system.integrate(frame)
        system.finish()
        arrays = system.export()
    assert system.frames_coloured == 4
    vertices, colours = ply_colours(write_mesh(arrays, tmp_path / "room.ply", colour="rgb"))
    walls = vertices[:, 2] > 0.3
    assert walls.sum() > 50 and np.all(colours[walls] == WALL, axis=1).mean() > 0.9
    with pytest.raises(ValueError, match="colour must be one of"):
        write_mesh(arrays, tmp_path / "bad.ply", colour="sepia")
    assert open_sequence(coloured_room, frames=1).reads_colour is False  # colour is read only when asked for
