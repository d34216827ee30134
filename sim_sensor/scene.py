"""A procedural room from a seed: the labelled solids, and their labelled triangle mesh.

Two generators make rooms: "v1", the basic rooms (the default, frozen: the benchmark rooms and the
shipped training data depend on it; rooms.make_basic_room, placement.furnish_basic_room), and "v2",
the family rooms (more varied: U-shapes, many more kinds of furniture at any yaw, in the named
families of families.py; rooms.make_family_room, placement_family.furnish_family_room). The names
"v1" and "v2" are stored (room.json, cache keys, manifests) and typed (--generator), so they stay.
The same seed and generator always give the same room.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from scfusion_ti import labels
from sim_sensor.families import FAMILIES, FAMILY_NAMES
from sim_sensor.placement import PlacedPiece, furnish_basic_room
from sim_sensor.placement_family import furnish_family_room
from sim_sensor.primitives import Primitive, bounds_of
from sim_sensor.rooms import Room, make_basic_room, make_family_room, shell_primitives

# Independent random streams per stage, so that changing one stage leaves the others as they were.
ROOM_STREAM, FURNITURE_STREAM, TRAJECTORY_STREAM, NOISE_STREAM, FAMILY_STREAM = 1, 2, 3, 4, 5
GENERATORS = ("v1", "v2")


def stream(seed: int, stage: int, generator: str = "v1") -> np.random.Generator:
    """The random stream of one stage of room `seed`; v2's streams are unrelated to v1's."""
    return np.random.default_rng((seed, stage) if generator == "v1" else (seed, stage, GENERATORS.index(generator)))


@dataclass(frozen=True)
class Scene:
    seed: int
    room: Room
    room_type: str
    primitives: tuple[Primitive, ...]  # the shell (group -1) then the furniture (group >= 0)
    pieces: tuple[PlacedPiece, ...]
    generator: str = "v1"
    family: str | None = None  # v2 rooms' family (sim_sensor.families); v1 rooms have none

    def bounds(self) -> np.ndarray:
        """World AABB [[min], [max]] of every solid."""
        return bounds_of(self.primitives)

    def labels_present(self) -> set[int]:
        return {p.label for p in self.primitives}

    def to_json(self) -> dict:
        """The room as JSON; v1 rooms exactly as before v2 existed (no generator: read it as v1),
        v2 rooms add their generator, family and each piece's yaw."""
        info = {
            "seed": self.seed,
            "room_type": self.room_type,
            "room": self.room.to_json(),
            "pieces": [_piece_json(p) for p in self.pieces],
            "labels": sorted(labels.NAMES[i] for i in self.labels_present()),
        }
        if self.generator != "v1":
            info.update(generator=self.generator, family=self.family)
        return info


def _piece_json(piece: PlacedPiece) -> dict:
    info = {"name": piece.name, "group": piece.group, "bounds": np.round(piece.bounds, 4).tolist()}
    if piece.yaw is not None:
        info["yaw"] = round(piece.yaw, 4)
    return info


def build_scene(seed: int, generator: str = "v1") -> Scene:
    """The room of `seed` made by `generator` ("v1" or "v2"): the same seed and generator always
    give the same room."""
    if seed < 0:
        raise ValueError(f"room seed must be >= 0 (got {seed})")
    check_generator(generator)
    if generator == "v1":
        room = make_basic_room(stream(seed, ROOM_STREAM))
        room_type, furniture, pieces = furnish_basic_room(room, stream(seed, FURNITURE_STREAM))
        family = None
    else:
        family = family_of(seed)
        room = make_family_room(stream(seed, ROOM_STREAM, generator), FAMILIES[family])
        room_type, furniture, pieces = furnish_family_room(room, stream(seed, FURNITURE_STREAM, generator),
                                                           FAMILIES[family])
    return Scene(
        seed=seed,
        room=room,
        room_type=room_type,
        primitives=tuple(shell_primitives(room)) + tuple(furniture),
        pieces=tuple(pieces),
        generator=generator,
        family=family,
    )


def family_of(seed: int) -> str:
    """The family of v2 room `seed`, without building the room (for splitting seeds by family)."""
    if seed < 0:
        raise ValueError(f"room seed must be >= 0 (got {seed})")
    rng = stream(seed, FAMILY_STREAM, "v2")
    return FAMILY_NAMES[int(rng.integers(len(FAMILY_NAMES)))]


def check_generator(generator: str) -> None:
    if generator not in GENERATORS:
        raise ValueError(f"unknown room generator {generator!r} (choose from {', '.join(GENERATORS)})")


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
