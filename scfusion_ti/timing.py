"""Per-stage latency: wall-clock samples in milliseconds, summarised as mean, std, p95 and count."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Callable, Iterator

import numpy as np


def summarize_ms(samples: list[float] | np.ndarray) -> dict[str, float | int]:
    """{"mean_ms", "std_ms", "p95_ms", "count"}; zeros for no samples."""
    values = np.asarray(samples, dtype=np.float64)
    if values.size == 0:
        return {"mean_ms": 0.0, "std_ms": 0.0, "p95_ms": 0.0, "count": 0}
    return {
        "mean_ms": float(values.mean()),
        "std_ms": float(values.std()),
        "p95_ms": float(np.percentile(values, 95)),
        "count": int(values.size),
    }


class StageTimer:
    """Collects samples per stage name. `sync` (e.g. ti.sync) runs before each clock read,
    so asynchronous device work is counted in the stage that launched it."""

    def __init__(self, sync: Callable[[], None] | None = None) -> None:
        self._sync = sync or (lambda: None)
        self.samples: dict[str, list[float]] = defaultdict(list)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self._sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.samples[name].append((time.perf_counter() - start) * 1000.0)

    def add(self, name: str, milliseconds: float) -> None:
        self.samples[name].append(float(milliseconds))

    def summary(self, names: list[str] | tuple[str, ...] | None = None) -> dict[str, dict[str, float | int]]:
        keys = names if names is not None else sorted(self.samples)
        return {name: summarize_ms(self.samples.get(name, [])) for name in keys}
