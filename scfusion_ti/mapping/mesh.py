"""Pictures of the occupied space: a surface mesh (marching cubes on the occupied indicator) with
per-vertex class colours, and a point cloud of occupied voxel centres with labels. Both are made in
the map frame (y up, metres) and written in the recording's world frame (`in_frame`, the default of
`output.frame`) or the map frame: as PLY with a per-vertex `label` property (our writer, ply.py),
the mesh also as OBJ or GLB through trimesh (`surface_trimesh`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import distance_transform_edt
from skimage.measure import marching_cubes

from scfusion_ti.errors import UserError
from scfusion_ti.labels import colorize
from scfusion_ti.mapping.export import STATE_OCCUPIED, STATE_UNKNOWN
from scfusion_ti.mapping.ply import write_ply

if TYPE_CHECKING:
    import trimesh

UNLABELLED_COLOR = np.array([128, 128, 128], dtype=np.uint8)
COLOUR_REACH_VOXELS = 6.0  # an occupied voxel without fused colour takes the nearest one's within this
FRAME_COMMENT = "scfusion-ti map frame: y up, metres (world = inverse(world_to_map) * map)"
WORLD_FRAME_COMMENT = "scfusion-ti world frame of the recording, metres (map = world_to_map * world)"
FRAME_COMMENTS = {"map": FRAME_COMMENT, "world": WORLD_FRAME_COMMENT}


COLOUR_CHOICES = ("class", "rgb")


@dataclass(frozen=True)
class SurfaceMesh:
    vertices: np.ndarray  # (V, 3) float64, map frame
    faces: np.ndarray  # (F, 3) int32
    labels: np.ndarray  # (V,) uint8: label of the occupied voxel each vertex belongs to
    rgb: np.ndarray | None = None  # (V, 3) uint8 fused RGB where the map has colour; else class colours

    @property
    def colors(self) -> np.ndarray:
        return label_colors(self.labels) if self.rgb is None else self.rgb


def label_colors(labels: np.ndarray) -> np.ndarray:
    """Class colours, grey for occupied voxels without a label (0)."""
    colors = colorize(labels).copy()
    colors[labels == 0] = UNLABELLED_COLOR
    return colors


def occupied_surface_mesh(exported: dict[str, np.ndarray], colour: str = "class") -> SurfaceMesh:
    """The visible surface of the occupied voxels of a map.npz dict: marching cubes at 0.5 on the
    occupied indicator, keeping only the triangles between occupied and observed-empty voxels. So the
    occupied band's far side and sides (where it meets unknown space, up to 6 sigma behind the
    surface) are left out. Vertices lie between an occupied and an empty voxel centre.
    colour "rgb": each vertex takes the fused colour of its occupied voxel (`nearest_fused_colour`),
    class colours where there is none (completed, unseen space)."""
    assert colour in COLOUR_CHOICES, f"unknown colour {colour!r}"
    state = exported["state"]
    occupied = state == STATE_OCCUPIED
    if not occupied.any():
        return _empty_mesh()
    # Crop to the occupied voxels and their neighbours; one unknown layer around closes the volume.
    cells = np.argwhere(occupied)
    low = np.maximum(cells.min(axis=0) - 1, 0)
    high = np.minimum(cells.max(axis=0) + 2, state.shape)
    region = np.pad(state[tuple(slice(a, b) for a, b in zip(low, high))], 1, constant_values=STATE_UNKNOWN)
    inside = region == STATE_OCCUPIED
    vertices, faces, _, _ = marching_cubes(inside.astype(np.float32), level=0.5, allow_degenerate=False)
    keep = ~_next_to(region == STATE_UNKNOWN, vertices)[faces].any(axis=1)
    used, faces = np.unique(faces[keep], return_inverse=True)
    if len(used) == 0:
        return _empty_mesh()
    vertices = vertices[used]
    cell = _nearest(inside, vertices) - 1 + low
    labels = exported["label"][tuple(cell.T)]
    positions = exported["origin"] + (vertices - 1 + low + 0.5) * float(exported["voxel_size"])
    mesh = SurfaceMesh(positions, faces.reshape(-1, 3).astype(np.int32), labels.astype(np.uint8))
    if colour == "rgb" and "colour" in exported:
        rgb, has_colour = nearest_fused_colour(exported)
        at = tuple(cell.T)
        colours = label_colors(mesh.labels)
        colours[has_colour[at]] = rgb[at][has_colour[at]]
        mesh = SurfaceMesh(mesh.vertices, mesh.faces, mesh.labels, colours)
    return mesh


def nearest_fused_colour(exported: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y, Z, 3) uint8 colour and (X, Y, Z) bool `has_colour` over map.npz's grid: each voxel's fused
    colour, or that of the nearest voxel with one within COLOUR_REACH_VOXELS. Colour is fused only
    within a voxel of the measured surface, while the occupied band reaches further behind it."""
    seen = exported["colour_weight"] > 0
    if not seen.any():
        return exported["colour"], seen
    distance, nearest = distance_transform_edt(~seen, return_indices=True)
    has_colour = distance <= COLOUR_REACH_VOXELS
    return exported["colour"][tuple(nearest)], has_colour


def _empty_mesh() -> SurfaceMesh:
    return SurfaceMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))


def _cube_corners(vertices: np.ndarray, shape: tuple[int, ...]):
    """The corners of each vertex's marching cube that the vertex was interpolated from: the two ends
    of its edge (distance 0.5), or all 8 for a vertex at the cube's centre (distance 0.87)."""
    base = np.floor(vertices).astype(np.int64)
    for offset in np.ndindex(2, 2, 2):
        corner = np.minimum(base + offset, np.array(shape) - 1)
        distance = np.linalg.norm(vertices - corner, axis=1)
        yield corner, distance, distance < 0.9


def _next_to(voxels: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Whether one of the voxels a vertex was interpolated from is set."""
    touching = np.zeros(len(vertices), bool)
    for corner, _, near in _cube_corners(vertices, voxels.shape):
        touching |= near & voxels[tuple(corner.T)]
    return touching


def _nearest(voxels: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """For each vertex, the nearest set voxel among those it was interpolated from."""
    best = np.zeros((len(vertices), 3), np.int64)
    best_distance = np.full(len(vertices), np.inf)
    for corner, distance, near in _cube_corners(vertices, voxels.shape):
        better = near & voxels[tuple(corner.T)] & (distance < best_distance)
        best[better], best_distance[better] = corner[better], distance[better]
    return best


def occupied_points(exported: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) map-frame centres of the occupied voxels and their (N,) labels."""
    cells = np.argwhere(exported["state"] == STATE_OCCUPIED)
    centres = exported["origin"] + (cells + 0.5) * float(exported["voxel_size"])
    return centres, exported["label"][tuple(cells.T)].astype(np.uint8)


def occupied_point_colours(exported: dict[str, np.ndarray], colour: str = "class") -> np.ndarray:
    """(N, 3) uint8 colours of the occupied voxels in `occupied_points` order: class colours, or
    ("rgb") the fused colour where there is one near (`nearest_fused_colour`)."""
    assert colour in COLOUR_CHOICES, f"unknown colour {colour!r}"
    cells = tuple(np.argwhere(exported["state"] == STATE_OCCUPIED).T)
    colours = label_colors(exported["label"][cells].astype(np.uint8))
    if colour == "rgb" and "colour" in exported:
        rgb, has_colour = nearest_fused_colour(exported)
        seen = has_colour[cells]
        colours[seen] = rgb[cells][seen]
    return colours


def in_frame(positions: np.ndarray, world_to_map: np.ndarray, frame: str) -> np.ndarray:
    """Map-frame positions (N, 3) in `frame`: "map" as they are, "world" through inverse(world_to_map)."""
    if frame == "map":
        return positions
    assert frame == "world", f"unknown frame {frame!r}"
    map_to_world = np.linalg.inv(np.asarray(world_to_map, np.float64))
    return positions @ map_to_world[:3, :3].T + map_to_world[:3, 3]


def write_mesh_ply(path: Path | str, mesh: SurfaceMesh, frame: str = "map") -> None:
    """The mesh as PLY; `frame` only names the frame its vertices are in (see `in_frame`)."""
    write_ply(path, mesh.vertices, mesh.colors, faces=mesh.faces, extra_uchar={"label": mesh.labels},
              comments=(FRAME_COMMENTS[frame],))


def write_points_ply(
    path: Path | str, points: np.ndarray, labels: np.ndarray, frame: str = "map", colours: np.ndarray | None = None
) -> None:
    """The labelled points as PLY (class colours unless `colours` given); `frame` only names the
    frame they are in (see `in_frame`)."""
    colours = label_colors(labels) if colours is None else colours
    write_ply(path, points, colours, extra_uchar={"label": labels}, comments=(FRAME_COMMENTS[frame],))


# Mesh files by suffix. PLY is our writer's (write_ply: RGB and a uchar `label` per vertex, a comment
# naming the frame); trimesh's PLY export cannot carry that comment and adds an alpha channel, so it
# writes only the formats ours does not: OBJ (vertex colours) and GLB (vertex colours, `_label`).
MESH_SUFFIXES = (".ply", ".obj", ".glb")


def map_mesh(exported: dict[str, np.ndarray], frame: str = "world", colour: str = "class") -> SurfaceMesh:
    """`occupied_surface_mesh` of map.npz arrays with its vertices in `frame` ("world": the
    recording's, through inverse(world_to_map); "map")."""
    mesh = occupied_surface_mesh(exported, colour)
    return SurfaceMesh(in_frame(mesh.vertices, exported["world_to_map"], frame), mesh.faces, mesh.labels, mesh.rgb)


def surface_trimesh(mesh: SurfaceMesh, frame: str) -> trimesh.Trimesh:
    """The mesh as a trimesh.Trimesh, vertices and faces as they are (not processed): vertex colours
    (RGBA, opaque), the labels as vertex attribute `label`, the frame's words in metadata["frame"]."""
    import trimesh  # only here: a run's PLY files do not need it

    return trimesh.Trimesh(
        vertices=mesh.vertices, faces=mesh.faces, vertex_colors=mesh.colors, vertex_attributes={"label": mesh.labels},
        metadata={"frame": FRAME_COMMENTS[frame]}, process=False,
    )


def write_map_mesh(path: Path | str, exported: dict[str, np.ndarray], frame: str = "world", colour: str = "class") -> None:
    """The occupied surface of map.npz arrays as a mesh file, in `frame` ("world": the recording's;
    "map"), with class colours or ("rgb") the fused colours (see `occupied_surface_mesh`); the format
    by the suffix (MESH_SUFFIXES): .ply ours, .obj and .glb trimesh's."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise UserError(f"{path}: a mesh is written as {', '.join(MESH_SUFFIXES)} (by the file's suffix)")
    mesh = map_mesh(exported, frame, colour)
    if suffix == ".ply":
        write_mesh_ply(path, mesh, frame)
    else:
        surface_trimesh(mesh, frame).export(str(path), file_type=suffix[1:])


def write_map_points(path: Path | str, exported: dict[str, np.ndarray], frame: str = "world", colour: str = "class") -> None:
    """The occupied voxel centres of map.npz arrays, labelled, as PLY in `frame`, coloured as `colour`."""
    points, labels = occupied_points(exported)
    colours = occupied_point_colours(exported, colour)
    write_points_ply(path, in_frame(points, exported["world_to_map"], frame), labels, frame, colours)
