"""Whether a sequence's depth is plausible for the units it is read in: a depth folder of zeros, or
depth in metres stored as integers (a 3 m wall becomes 3 units, read as 3 mm), otherwise runs to
the end with an empty map and no word said. `DepthUnitsCheck` looks at the first frames of a pass
and warns once, saying what to change (--depth-scale, or the format it was read as)."""

from __future__ import annotations

import logging
import math

import numpy as np

log = logging.getLogger("scfusion")

FRAMES_TO_JUDGE = 10  # the verdict comes after this many frames (or at the end of a shorter pass)
NEAREST_PLAUSIBLE_M = 0.05  # "most valid depths under 5 cm": no depth camera sees the room that close
FARTHEST_PLAUSIBLE_M = 20.0  # nor that far
IMPLAUSIBLE_SHARE = 0.5  # "most": more than this share of the valid pixels
TYPICAL_ROOM_DEPTH_M = 2.0  # what a suggested scale aims the median depth at
COMMON_SCALES = (1.0, 10.0, 100.0, 1000.0, 4000.0, 5000.0, 10000.0)  # raw units per metre in the wild
_SUBSAMPLE = 4  # every 4th pixel in each direction is plenty for a median


class DepthUnitsCheck:
    """Feed it each frame's depth in metres (`add`); `finish` at the end of the pass. `warning` is
    the one warning given (None while the depth looks right). root: named in the warning;
    depth_scale: the raw units per metre the depth was read with; scale_origin: where that scale
    came from (e.g. "scannet default")."""

    def __init__(self, root: str, depth_scale: float, scale_origin: str) -> None:
        self.root = root
        self.depth_scale = float(depth_scale)
        self.scale_origin = scale_origin
        self.warning: str | None = None
        self._frames = 0
        self._samples: list[np.ndarray] = []
        self._judged = False

    def add(self, depth_m: np.ndarray) -> None:
        if self._judged:
            return
        sample = depth_m[::_SUBSAMPLE, ::_SUBSAMPLE]
        self._samples.append(sample[np.isfinite(sample) & (sample > 0)])
        self._frames += 1
        if self._frames >= FRAMES_TO_JUDGE:
            self._judge()

    def finish(self) -> None:
        if not self._judged and self._frames:
            self._judge()

    def _judge(self) -> None:
        self._judged = True
        valid = np.concatenate(self._samples) if self._samples else np.zeros(0, np.float32)
        self._samples = []
        self.warning = self._problem(valid)
        if self.warning is not None:
            log.warning("%s", self.warning)

    def _problem(self, valid: np.ndarray) -> str | None:
        frames = f"the first {self._frames} frame{'s' if self._frames != 1 else ''}"
        reading = f"read at {self.depth_scale:g} raw units per metre ({self.scale_origin})"
        if valid.size == 0:
            return (f"{self.root}: the depth of {frames} is 0 (a hole) at every pixel, so the map stays empty; "
                    "check that the depth folder holds the depth camera's 16-bit images and that the format "
                    "is the right one")
        median = float(np.median(valid))
        if np.mean(valid < NEAREST_PLAUSIBLE_M) > IMPLAUSIBLE_SHARE:
            kind = f"under {NEAREST_PLAUSIBLE_M * 100:g} cm"
        elif np.mean(valid > FARTHEST_PLAUSIBLE_M) > IMPLAUSIBLE_SHARE:
            kind = f"over {FARTHEST_PLAUSIBLE_M:g} m"
        else:
            return None
        suggestion = suggested_scale(median * self.depth_scale)
        fix = (f"pass --depth-scale {suggestion:g} (median {median * self.depth_scale / suggestion:.2f} m then)"
               if suggestion is not None else "pass --depth-scale with the raw units per metre")
        return (f"{self.root}: most valid depths of {frames} are {kind} (median {median:.3g} m, {reading}): "
                f"the depth is probably in other units; {fix}, or check that the format is the right one")


def suggested_scale(median_raw: float) -> float | None:
    """The common scale (raw units per metre) that puts this median raw depth nearest a typical
    room depth, if one puts it between the plausible bounds."""
    plausible = [scale for scale in COMMON_SCALES
                 if NEAREST_PLAUSIBLE_M * 4 <= median_raw / scale <= FARTHEST_PLAUSIBLE_M / 2]
    if not plausible:
        return None
    return min(plausible, key=lambda scale: abs(math.log(median_raw / scale / TYPICAL_ROOM_DEPTH_M)))
