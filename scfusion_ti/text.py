"""Paths as a user reads them. A file name need not be UTF-8: Python hands such bytes over as lone
surrogates ('\\udcff'), which a UTF-8 file or terminal refuses (UnicodeEncodeError). `printable`
shows those bytes as escapes ('\\xff') instead, for summaries, markers and messages; the path itself
is used as it is, so the files are still found."""

from __future__ import annotations

import os


def printable(text: str | os.PathLike[str]) -> str:
    """`text` with every byte that is not UTF-8 shown as a \\xNN escape; other text unchanged."""
    text = os.fspath(text)
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # a lone surrogate that stands for no byte (no file name holds one)
        return "".join(printable(char) if not "\ud800" <= char <= "\udfff" or "\udc80" <= char <= "\udcff"
                       else f"\\u{ord(char):04x}" for char in text)
