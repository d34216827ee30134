"""The framing of what crosses the completion worker process's pipes, both ways: pickles, each
after its length (8 bytes, big-endian); first the owner's setup, then jobs and outcomes, and the
control messages below. Standard library only: the child (`worker_child.py`) reads its setup with
it before it may import anything else.
"""

from __future__ import annotations

import pickle
import struct
from typing import IO, Any

_LENGTH = struct.Struct(">Q")

WARM_UP = "warm-up"  # owner -> child: run the network and the CRF once
WARMED = "warmed"  # child -> owner: done (or failed: a broken completer fails on its first box)
STOP = None  # owner -> child: exit after the jobs before this one


class ChannelClosed(EOFError):
    """The other side closed its end of the pipe (or exited)."""


def encode(message: Any) -> bytes:
    """`message` pickled, after its length: what `write_frame` sends (pickling errors raise here)."""
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    return _LENGTH.pack(len(data)) + data


def write_frame(stream: IO[bytes], frame: bytes) -> None:
    """Send an `encode`d message and flush (OSError, e.g. BrokenPipeError, once the reader is gone)."""
    stream.write(frame)
    stream.flush()


def write_message(stream: IO[bytes], message: Any) -> None:
    """Pickle `message` onto `stream` after its length, and flush."""
    write_frame(stream, encode(message))


def read_message(stream: IO[bytes]) -> Any:
    """The next message on `stream`; ChannelClosed at the end of the stream (also mid-message)."""
    header = _read_exactly(stream, _LENGTH.size)
    return pickle.loads(_read_exactly(stream, _LENGTH.unpack(header)[0]))


def _read_exactly(stream: IO[bytes], size: int) -> bytes:
    chunks, left = [], size
    while left > 0:
        chunk = stream.read(left)
        if not chunk:
            raise ChannelClosed()
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)
