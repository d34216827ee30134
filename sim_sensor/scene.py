"""A procedural room from a seed: the labelled solids, and their labelled triangle mesh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from scfusion_ti import labels
from sim_sensor.placement import PlacedPiece, furnish
from sim_sensor.primitives import Primitive, bounds_of
from sim_sensor.rooms import Room, make_room, shell_primitives

# Independent random streams per stage, so that changing one stage leaves the others as they were.
ROOM_STREAM, FURNITURE_STREAM, TRAJECTORY_STREAM, NOISE_STREAM = 1, 2, 3, 4


@dataclass(frozen=True)
class Scene:
    seed: int
    room: Room
    room_type: str
    primitives: tuple[Primitive, ...]  # the shell (group -1) then the furniture (group >= 0)
    pieces: tuple[PlacedPiece, ...]

    def bounds(self) -> np.ndarray:
        """World AABB [[min], [max]] of every solid."""
        return bounds_of(self.primitives)

    def labels_present(self) -> set[int]:
        return {p.label for p in self.primitives}

    def to_json(self) -> dict:
        return {
            "seed": self.seed,
            "room_type": self.room_type,
            "room": self.room.to_json(),
            "pieces": [
                {"name": p.name, "group": p.group, "bounds": np.round(p.bounds, 4).tolist()} for p in self.pieces
            ],
            "labels": sorted(labels.NAMES[i] for i in self.labels_present()),
        }


def build_scene(seed: int) -> Scene:
    """The room of `seed`: the same seed always gives the same room."""
    if seed < 0:
        raise ValueError(f"room seed must be >= 0 (got {seed})")
    room = make_room(np.random.default_rng((seed, ROOM_STREAM)))
    room_type, furniture, pieces = furnish(room, np.random.default_rng((seed, FURNITURE_STREAM)))
    return Scene(
        seed=seed,
        room=room,
        room_type=room_type,
        primitives=tuple(shell_primitives(room)) + tuple(furniture),
        pieces=tuple(pieces),
    )


@dataclass(frozen=True)
class LabelledMesh:
    mesh: trimesh.Trimesh
    face_labels: np.ndarray  # (F,) uint8

    def coloured(self) -> trimesh.Trimesh:
        """A copy with faces coloured by class (scfusion_ti.labels palette)."""
        mesh = self.mesh.copy()
        rgb = labels.colorize(self.face_labels)
        mesh.visual.face_colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
        return mesh


def scene_mesh(scene: Scene, only: set[int] | None = None) -> LabelledMesh:
    """All solids as one triangle mesh with a class per face (optionally only some classes)."""
    pieces = [p for p in scene.primitives if only is None or p.label in only]
    meshes = [p.to_mesh() for p in pieces]
    face_labels = np.concatenate([np.full(len(m.faces), p.label, np.uint8) for p, m in zip(pieces, meshes)])
    return LabelledMesh(trimesh.util.concatenate(meshes), face_labels)


def meshes_by_label(scene: Scene) -> dict[int, trimesh.Trimesh]:
    """One mesh per class present, for renderers that draw a class at a time."""
    by_label: dict[int, list[trimesh.Trimesh]] = {}
    for primitive in scene.primitives:
        by_label.setdefault(primitive.label, []).append(primitive.to_mesh())
    return {label: trimesh.util.concatenate(meshes) for label, meshes in sorted(by_label.items())}
