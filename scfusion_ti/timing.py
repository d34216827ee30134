"""Per-stage latency: wall-clock samples in milliseconds, summarised as mean, std, p95 and count.

A run keeps its samples in bounded memory (`Samples`): a stage timed once per frame would
otherwise keep every frame's number (with the other per-frame records, a 100,000-frame run grew
by 0.56 KB per frame). Count, mean and std are exact however many samples came; p95 is exact
while a stage has at most `EXACT_SAMPLES` samples (all kept, the numbers np.percentile gives),
and beyond that comes from a histogram of log-spaced bins `P95_BIN_RATIO` wide, within half a bin
(0.5 %) of the exact value."""

from __future__ import annotations

import math
import time
from array import array
from collections import defaultdict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Callable

import numpy as np

EXACT_SAMPLES = 8192  # per stage: kept as they came (64 KiB); beyond, the histogram
P95_BIN_RATIO = 1.01  # bin edges lo * ratio**i: every bin 1 % wide
P95_LOWEST_MS = 1e-4  # bins cover 0.1 us ...
P95_HIGHEST_MS = 1e7  # ... to 2.8 hours (values outside go into the first or last bin)
_LOG_RATIO = math.log(P95_BIN_RATIO)
P95_BINS = int(math.ceil(math.log(P95_HIGHEST_MS / P95_LOWEST_MS) / _LOG_RATIO))  # 2,546 bins, 20 KiB


class Samples:
    """One stage's samples (ms) in bounded memory: `append` one, `summary()` for the numbers; a
    list's `len`, truth value, iteration and `max` over the samples kept (all of them while there
    are at most `exact`, else the first `exact`; `count`, `max_ms` and `summary` cover all)."""

    __slots__ = ("exact", "count", "max_ms", "_kept", "_mean", "_m2", "_min", "_bins")

    def __init__(self, values: Iterable[float] = (), exact: int | None = None) -> None:
        self.exact = int(EXACT_SAMPLES if exact is None else exact)
        self.count = 0
        self.max_ms = -math.inf
        self._kept = array("d")
        self._mean = 0.0  # Welford's running mean and sum of squared deviations, over all samples
        self._m2 = 0.0
        self._min = math.inf
        self._bins: np.ndarray | None = None  # the histogram, once past `exact`
        for value in values:
            self.append(value)

    def append(self, milliseconds: float) -> None:
        value = float(milliseconds)
        self.count += 1
        delta = value - self._mean
        self._mean += delta / self.count
        self._m2 += delta * (value - self._mean)
        self._min = min(self._min, value)
        self.max_ms = max(self.max_ms, value)
        if self.count <= self.exact:
            self._kept.append(value)
            return
        if self._bins is None:
            self._bins = np.bincount(_bin_of(np.frombuffer(self._kept, np.float64)), minlength=P95_BINS)
        self._bins[_bin_of_one(value)] += 1

    @property
    def stored(self) -> int:
        """How many numbers are kept: the samples held (at most `exact`) and histogram bins."""
        return len(self._kept) + (0 if self._bins is None else len(self._bins))

    def values(self) -> np.ndarray:
        """The samples kept (every one while count <= exact), float64, in arrival order."""
        return np.frombuffer(self._kept, np.float64).copy() if self._kept else np.zeros(0, np.float64)

    def summary(self) -> dict[str, float | int]:
        """{"mean_ms", "std_ms", "p95_ms", "count"}, as `summarize_ms` of all the samples."""
        if self.count == 0:
            return {"mean_ms": 0.0, "std_ms": 0.0, "p95_ms": 0.0, "count": 0}
        if self._bins is None:  # every sample kept: exactly what numpy makes of them
            return summarize_ms(self.values())
        return {
            "mean_ms": float(self._mean),
            "std_ms": float(math.sqrt(max(self._m2, 0.0) / self.count)),
            "p95_ms": self._histogram_percentile(95.0),
            "count": int(self.count),
        }

    def _histogram_percentile(self, percent: float) -> float:
        """np.percentile's order statistic (linear interpolation's lower one) from the histogram:
        its bin's geometric centre, within the samples' range."""
        assert self._bins is not None
        rank = percent / 100.0 * (self.count - 1)
        index = int(np.searchsorted(np.cumsum(self._bins), math.floor(rank), side="right"))
        centre = P95_LOWEST_MS * P95_BIN_RATIO ** (min(index, P95_BINS - 1) + 0.5)
        return float(min(max(centre, self._min), self.max_ms))

    def __len__(self) -> int:
        return self.count

    def __bool__(self) -> bool:
        return self.count > 0

    def __iter__(self) -> Iterator[float]:
        return iter(self._kept)

    def __repr__(self) -> str:
        return f"Samples(count={self.count}, kept={len(self._kept)})"


def _bin_of(values: np.ndarray) -> np.ndarray:
    ratio = np.maximum(values, P95_LOWEST_MS) / P95_LOWEST_MS
    return np.clip(np.floor(np.log(ratio) / _LOG_RATIO), 0, P95_BINS - 1).astype(np.int64)


def _bin_of_one(value: float) -> int:
    if not value > P95_LOWEST_MS:  # also NaN
        return 0
    return min(int(math.log(value / P95_LOWEST_MS) / _LOG_RATIO), P95_BINS - 1)


def summarize_ms(samples: Samples | list[float] | np.ndarray) -> dict[str, float | int]:
    """{"mean_ms", "std_ms", "p95_ms", "count"}; zeros for no samples."""
    if isinstance(samples, Samples):
        return samples.summary()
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
    """Collects samples per stage name (`Samples`: bounded however long a run is). `sync` (e.g.
    ti.sync) runs before each clock read, so asynchronous device work is counted in the stage that
    launched it."""

    def __init__(self, sync: Callable[[], None] | None = None) -> None:
        self._sync = sync or (lambda: None)
        self.samples: dict[str, Samples] = defaultdict(Samples)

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
