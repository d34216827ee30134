"""The input's warnings, for summary.md: what the readers (`scfusion_ti/sensor/`) and the simulated
sensor (`sim_sensor/`) warned of while a run opened and read its recording, e.g. a truncated .sens
("the header lists 50 frames, the file ends after 40 complete ones"), stray lines of a trajectory
file, intrinsics made for another image size, stream settings that do not apply.

They are collected from the "scfusion" logger (a warning still goes to stderr as it is logged), so
that every reader's warnings reach the summary without each reader keeping a list. Warnings that
reach the summary another way are marked so when logged (`extra=scfusion_ti.sensor.base.IN_SUMMARY`)
and left out: each skipped frame (counted by reason in the frame counts), each frame without colour
(counted in the colour line), the recording without colour (the colour warning). At most
`MAX_WARNINGS` distinct messages are kept, and how many more there were."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from scfusion_ti.text import printable

LOGGER = "scfusion"
MAX_WARNINGS = 20
_PACKAGE_ROOT = Path(__file__).resolve().parents[2]
INPUT_CODE = (_PACKAGE_ROOT / "scfusion_ti" / "sensor", _PACKAGE_ROOT / "sim_sensor")


class InputWarnings(logging.Handler):
    """Collects the distinct input warnings logged while attached (`collect_input_warnings`)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self._seen: dict[str, None] = {}  # insertion-ordered set
        self.more = 0  # distinct messages beyond MAX_WARNINGS

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(record, "in_summary", False) or not _from_input_code(record.pathname):
            return
        try:
            text = printable(record.getMessage())
        except Exception:  # a malformed record is the logging call's fault: never the run's
            return
        if text in self._seen:
            return
        if len(self._seen) >= MAX_WARNINGS:
            self.more += 1
            return
        self._seen[text] = None

    @property
    def messages(self) -> list[str]:
        extra = [f"... and {self.more} more warnings (see the log)"] if self.more else []
        return [*self._seen, *extra]


def _from_input_code(pathname: str) -> bool:
    try:
        path = Path(pathname).resolve()
    except (OSError, RuntimeError):
        return False
    return any(path.is_relative_to(root) for root in INPUT_CODE)


@contextmanager
def collect_input_warnings(collector: InputWarnings | None = None) -> Iterator[InputWarnings]:
    """Collect the input warnings logged inside the block (into `collector`, or a new one)."""
    handler = collector if collector is not None else InputWarnings()
    logger = logging.getLogger(LOGGER)
    logger.addHandler(handler)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
