"""`scfusion profile --find-max-rate`: the highest sensor rate a setting sustains, by bisection over
short live playback runs. The search is a pure function of a `holds(rate) -> bool` trial, so any
criterion (no frame dropped; completion lag under a bound) and any pipeline (a fake in the tests)
can be searched the same way."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable


@dataclass(frozen=True)
class RateSearch:
    """held_hz: the highest rate tried that held (None: not even `low_limit`); failed_hz: the lowest
    rate tried above it that failed (None: even `high_limit` held, the search stopped there);
    tried: every (rate, held) in the order run."""

    held_hz: float | None
    failed_hz: float | None
    tried: list[tuple[float, bool]] = field(default_factory=list)

    @property
    def bracket_ratio(self) -> float | None:
        """failed_hz / held_hz: how tight the answer is (<= 1 + tolerance when the search converged)."""
        if self.held_hz is None or self.failed_hz is None:
            return None
        return self.failed_hz / self.held_hz


def find_max_rate(holds: Callable[[float], bool], start_hz: float = 30.0, low_limit_hz: float = 1.0,
                  high_limit_hz: float = 240.0, tolerance: float = 0.1) -> RateSearch:
    """Double (or halve) from start_hz until a trial's outcome changes, then bisect geometrically until
    the failing rate is within `tolerance` of the held one. Assumes holding is monotone in the rate."""
    assert 0 < low_limit_hz <= start_hz <= high_limit_hz and tolerance > 0, "rates must be ordered and positive"
    tried: list[tuple[float, bool]] = []

    def trial(rate: float) -> bool:
        held = bool(holds(rate))
        tried.append((rate, held))
        return held

    rate = start_hz
    if trial(rate):
        held = rate
        while True:
            rate = min(rate * 2, high_limit_hz)
            if rate <= held:
                return RateSearch(held, None, tried)  # holds up to the high limit
            if not trial(rate):
                failed = rate
                break
            held = rate
    else:
        failed = rate
        while True:
            rate = max(rate / 2, low_limit_hz)
            if rate >= failed:
                return RateSearch(None, failed, tried)  # fails even at the low limit
            if trial(rate):
                held = rate
                break
            failed = rate
    while failed / held > 1 + tolerance:
        middle = math.sqrt(held * failed)
        if trial(middle):
            held = middle
        else:
            failed = middle
    return RateSearch(held, failed, tried)


@dataclass(frozen=True)
class RateRange:
    """How far to trust a search's answer, from repeated trials near it.

    plan_hz: the highest rate tried near the answer that held in every one of its repeats (the rate
    to plan with; None: none did, down to the lowest rate tried); high_hz: the highest rate that held
    in at least one trial, the bisection's included (None: none held); trials: (rate, runs held,
    runs) in the order run."""

    plan_hz: float | None
    high_hz: float | None
    trials: list[tuple[float, int, int]] = field(default_factory=list)

    @property
    def spread(self) -> float | None:
        """high_hz / plan_hz: 1 when every repeat agreed."""
        if self.plan_hz is None or self.high_hz is None:
            return None
        return self.high_hz / self.plan_hz


def rate_range(run_holds: Callable[[float], bool], search: RateSearch, repeats: int = 3, tolerance: float = 0.1,
               max_steps_down: int = 4) -> RateRange:
    """Repeat trials around `search`'s answer: `repeats` runs at the failed rate (where the search
    ended with one), then at the held rate, then down by factors of 1 + tolerance until a rate holds
    in every run (at most `max_steps_down` steps below the held rate). `run_holds(rate)` is one run.
    A rate a single trial held need not hold the next time: the range is what repeated runs show."""
    assert repeats >= 1 and tolerance > 0 and max_steps_down >= 0, "repeats >= 1, tolerance > 0"
    held_once = [rate for rate, held in search.tried if held]
    trials: list[tuple[float, int, int]] = []

    def repeated(rate: float) -> int:
        held = sum(bool(run_holds(rate)) for _ in range(repeats))
        trials.append((rate, held, repeats))
        if held:
            held_once.append(rate)
        return held

    if search.held_hz is None:
        return RateRange(None, None, trials)
    if search.failed_hz is not None:
        repeated(search.failed_hz)
    plan = None
    rate = search.held_hz
    for _ in range(max_steps_down + 1):
        if repeated(rate) == repeats:
            plan = rate
            break
        rate /= 1 + tolerance
    return RateRange(plan, max(held_once) if held_once else None, trials)
