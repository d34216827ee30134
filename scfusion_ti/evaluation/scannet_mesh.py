"""Ground truth from a ScanNet labelled mesh (`scene0000_00_vh_clean_2.labels.ply`: vertices in the
scan's world frame with an NYU40 id per vertex, the `label` property) for `scfusion eval-scene RUN
--scannet-gt PLY`: the surface voxelized on a grid and labelled with our classes (labels.NYU40).

Voxelization: every triangle is sampled on a barycentric lattice dense enough that no point of the
triangle is farther than a quarter voxel from a sample (so every voxel the surface crosses by more
than that gets samples); a sample takes the label of its triangle's nearest corner; a voxel takes
the label most of its samples have. A mesh gives surfaces only, nothing inside furniture or behind
walls, so of the scene scores the -s columns (surface voxels) are the ones to read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import VoxelGrid
from scfusion_ti.labels import from_nyu40_ids

MAX_SAMPLES = 200_000_000  # a mesh needing more at this voxel size is refused (memory), not sampled


def read_labelled_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64, faces (F, 3) int64, NYU40 ids (N,)) of a labelled PLY mesh; a
    UserError naming the file if it is not one."""
    import trimesh  # seconds to import: only for --scannet-gt

    if not Path(path).is_file():
        raise UserError(f"{path}: labelled mesh not found")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
        ids = mesh.metadata["_ply_raw"]["vertex"]["data"]["label"]
    except (KeyError, ValueError, TypeError, IndexError) as error:
        raise UserError(f"{path}: not a labelled PLY mesh (a vertex 'label' property is needed: {error})") from None
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    if len(faces) == 0 or not np.all(np.isfinite(vertices)):
        raise UserError(f"{path}: a labelled mesh with no faces or non-finite vertices")
    return vertices, faces, np.asarray(ids).reshape(-1)


def voxelize_labelled_mesh(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, voxel_size: float,
                           chunk: int = 20_000) -> VoxelGrid:
    """The voxels the surface crosses, each with its majority label (`labels`: our class per vertex,
    0 unlabelled; a voxel whose samples are all unlabelled stays 0). Module docstring."""
    assert voxel_size > 0 and labels.shape == (len(vertices),)
    origin = np.floor(vertices.min(axis=0) / voxel_size) * voxel_size - voxel_size
    shape = tuple(int(n) for n in np.ceil((vertices.max(axis=0) - origin) / voxel_size).astype(int) + 2)
    corners = vertices[faces]  # (F, 3, 3)
    longest = np.max(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1), axis=1)
    steps = np.maximum(1, np.ceil(longest / (0.25 * voxel_size))).astype(np.int64)
    if int(((steps + 1) * (steps + 2) // 2).sum()) > MAX_SAMPLES:
        raise UserError(f"the mesh needs more than {MAX_SAMPLES} samples at voxel size {voxel_size:g} m")
    counts = np.zeros((int(np.prod(shape)), 12), np.int32)  # votes per voxel and class
    for start in range(0, len(faces), chunk):
        for step in np.unique(steps[start:start + chunk]):
            chosen = start + np.flatnonzero(steps[start:start + chunk] == step)
            _vote(counts, corners[chosen], labels[faces[chosen]], int(step), origin, voxel_size, shape)
    crossed = counts.sum(axis=1) > 0
    labelled = counts[:, 1:].argmax(axis=1) + 1
    grid = np.where(crossed & (counts[:, 1:].sum(axis=1) > 0), labelled, 0).astype(np.uint8)
    return VoxelGrid(grid.reshape(shape), origin, float(voxel_size))


def _vote(counts: np.ndarray, corners: np.ndarray, corner_labels: np.ndarray, step: int, origin: np.ndarray,
          voxel_size: float, shape: tuple[int, ...]) -> None:
    """Sample triangles (T, 3, 3) on the barycentric lattice of `step` divisions and add each
    sample's label (its nearest corner's) to the votes of the voxel it falls in."""
    i, j = np.meshgrid(np.arange(step + 1), np.arange(step + 1), indexing="ij")
    keep = i + j <= step
    weights = np.stack([i[keep], j[keep], step - i[keep] - j[keep]], axis=1) / step  # (S, 3)
    points = np.einsum("sc,tcd->tsd", weights, corners)  # (T, S, 3)
    nearest = weights.argmax(axis=1)  # the corner each sample is closest to, in barycentric terms
    sample_labels = corner_labels[:, nearest]  # (T, S)
    cells = np.floor((points - origin) / voxel_size).astype(np.int64).reshape(-1, 3)
    flat = np.ravel_multi_index(tuple(cells.T), shape)
    np.add.at(counts, (flat, sample_labels.reshape(-1).astype(np.int64)), 1)


def scannet_ground_truth(path: Path, voxel_size: float) -> VoxelGrid:
    """The labelled ScanNet mesh at `path` as ground truth on a grid of `voxel_size` metres."""
    vertices, faces, nyu40 = read_labelled_mesh(path)
    return voxelize_labelled_mesh(vertices, faces, from_nyu40_ids(nyu40), voxel_size)
