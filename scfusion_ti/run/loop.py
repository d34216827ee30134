"""The frame loop: sensor playback into the map owner, with a progress bar; a stop signal (checked
between frames) or Ctrl-C ends it early and cleanly (the caller still writes complete outputs)."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from tqdm import tqdm

from scfusion_ti.pipeline import SCFusion
from scfusion_ti.sensor.playback import SensorPlayback

log = logging.getLogger("scfusion")


@dataclass(frozen=True)
class LoopResult:
    delivered: int  # frames the owner got from playback
    dropped: int  # frames playback dropped because the owner fell behind
    interrupted: bool
    wall_s: float


def run_frames(system: SCFusion, playback: SensorPlayback, total: int | None, progress: bool = True,
               stop_requested: Callable[[], bool] = lambda: False) -> LoopResult:
    """Integrate every frame playback delivers, until the sequence ends, `stop_requested()` turns
    true (checked after each frame) or a KeyboardInterrupt."""
    bar = tqdm(total=total, unit="frame", desc="mapping", file=sys.stderr, disable=not progress, dynamic_ncols=True)
    interrupted = False
    start = time.perf_counter()
    try:
        with playback:
            for frame in playback:
                system.integrate(frame)
                bar.update(playback.received - bar.n)
                bar.set_postfix(dropped=playback.dropped, rejected=system.frames_rejected, refresh=False)
                if stop_requested():
                    interrupted = True
                    log.warning("stopped after %d integrated frames: writing the outputs", system.frames_integrated)
                    break
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted after %d integrated frames: writing the outputs", system.frames_integrated)
    finally:
        bar.close()
    return LoopResult(playback.delivered, playback.dropped, interrupted, time.perf_counter() - start)
