"""Model selection of back-end settings on validation rooms, in one process per room.

`scfusion accuracy` runs one `scfusion run` process per method and room, which is what a user gets,
but most of each run is process start, kernel loading and output writing. A sweep over many
settings of the CRF (or of anything downstream of the network's input) instead maps a room once per
variant in the same process, on one reused map (`OccupancyMap.reset_around_camera`), and scores each
variant's map in memory with the benchmark's own scoring (`scene_confusions`).

Why the network runs once per box, not once per variant: with `--sync-completion` the sequence of
network inputs depends only on occupancy and the unknown mask, which the CRF (labels and label
weights only) never changes, so every CRF variant asks the network the same questions in the same
order. `CachingCompleter` answers repeated inputs from memory (keyed by the input's bytes); a variant
that changed occupancy would simply miss the cache and run the network.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti import runtime
from scfusion_ti.completion.predictor import Completer, Completion
from scfusion_ti.config import Config, apply_override, config_from_dict, config_to_dict, load_config
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import SceneConfusions, load_ground_truth, map_prediction_from_arrays, scene_confusions
from scfusion_ti.mapping.occupancy_map import OccupancyMap
from scfusion_ti.pipeline import SCFusion
from scfusion_ti.sensor.base import SequenceReader

# Sections a variant may change: what acts after mapping. The map itself (map, input, sensor_model,
# submap) is made once per room and must be the same for every variant.
VARIANT_SECTIONS = ("crf", "fusion")


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: tuple[str, ...]  # section.key=value, applied after the sweep's base settings


class CachingCompleter:
    """A `Completer` that remembers its answers (labels, confidence and softmax) by input bytes."""

    def __init__(self, completer: Completer) -> None:
        self.completer = completer
        self._answers: dict[bytes, Completion] = {}
        self.hits = 0
        self.misses = 0

    def complete(self, submap: np.ndarray, with_softmax: bool = False) -> Completion:
        key = hashlib.sha1(np.ascontiguousarray(submap).view(np.uint8)).digest()
        answer = self._answers.get(key)
        if answer is None:
            self.misses += 1
            answer = self.completer.complete(submap, with_softmax=True)
            self._answers[key] = answer
        else:
            self.hits += 1
        return answer


def parse_variants(lines: list[str]) -> list[Variant]:
    """Variants from `NAME: key=value key=value ...` lines (blank lines and # comments skipped);
    `NAME:` alone is the base settings. Each key must be in VARIANT_SECTIONS."""
    variants: list[Variant] = []
    for number, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise UserError(f"variants line {number}: expected 'NAME: section.key=value ...' (got '{raw.strip()}')")
        name, rest = (part.strip() for part in line.split(":", 1))
        if not name or not name.replace("_", "").replace("-", "").isalnum():
            raise UserError(f"variants line {number}: a name of letters, digits, '-' and '_' is needed")
        overrides = tuple(rest.split())
        for override in overrides:
            if override.split(".", 1)[0] not in VARIANT_SECTIONS:
                raise UserError(f"variants line {number}: '{override}' is outside {', '.join(VARIANT_SECTIONS)}")
        variants.append(Variant(name, overrides))
    names = [variant.name for variant in variants]
    if not variants or len(set(names)) != len(names):
        raise UserError("variants: at least one, with distinct names")
    for variant in variants:
        load_config(overrides=list(variant.overrides))  # a bad value fails before any room runs
    return variants


def crf_options_left_off(variants: list[Variant], base_overrides: list[str]) -> list[str]:
    """Names of the variants that set CRF options while the CRF stays off (crf.enabled false: the default,
    unless the base settings or the variant turn it on): they would map exactly as no CRF."""
    names = []
    for variant in variants:
        sets_crf = any(o.startswith("crf.") and not o.startswith("crf.enabled=") for o in variant.overrides)
        if sets_crf and not load_config(overrides=[*base_overrides, *variant.overrides]).crf.enabled:
            names.append(variant.name)
    return names


def sweep_room(reader: SequenceReader, base: Config, variants: list[Variant], completer: Completer,
               ground_truth: Path) -> dict[str, SceneConfusions]:
    """Map the reader's frames once per variant (synchronous completion) on one reused map, and
    score each map against the ground truth; {variant name: confusions}."""
    first_pose = reader.first_valid_pose()
    if first_pose is None:
        raise UserError(f"{reader.root}: no frame with a usable pose")
    truth = load_ground_truth(ground_truth)
    frames = list(reader)
    runtime.init_taichi(base.pipeline.arch, base.pipeline.taichi_threads)
    occupancy_map = OccupancyMap.around_camera(base.map, first_pose, reader.world_to_map)
    caching = CachingCompleter(completer)
    scores: dict[str, SceneConfusions] = {}
    try:
        for variant in variants:
            config = _with_overrides(config_to_dict(base), variant)
            occupancy_map.reset_around_camera(first_pose)
            system = SCFusion(config, occupancy_map, reader.floor_height, caching)
            try:
                for frame in frames:
                    system.integrate(frame)
                system.finish()
                prediction = map_prediction_from_arrays(system.export(), config.fusion.mode)
            finally:
                system.stop_worker()
            scores[variant.name] = scene_confusions(truth, prediction)
    finally:
        occupancy_map.release()
    return scores


def _with_overrides(data: dict, variant: Variant) -> Config:
    for override in variant.overrides:
        apply_override(data, override)
    return config_from_dict(data)
