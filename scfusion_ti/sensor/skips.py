"""Why a single frame is skipped: the reasons, and the exception readers raise internally."""

from __future__ import annotations

from pathlib import Path


class SkipReason:
    """The reasons a frame is skipped; the keys of `SequenceReader.skipped.reasons`."""

    LOST_TRACKING = "lost tracking (-inf pose)"
    BAD_POSE = "bad pose"
    NO_POSE = "depth without a pose"
    UNREADABLE_DEPTH = "unreadable depth"
    BAD_DEPTH_FORMAT = "wrong depth dtype or channels"
    WRONG_DEPTH_SIZE = "wrong depth size"


class FrameSkip(Exception):
    """One frame cannot be used; the reader skips it, warns once naming `path`, and counts `reason`."""

    def __init__(self, reason: str, path: Path | str, detail: str) -> None:
        super().__init__(f"{path}: {detail}")
        self.reason = reason
        self.path = path
        self.detail = detail
