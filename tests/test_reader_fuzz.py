"""Fuzzing the recorded-sequence readers (hypothesis) over corrupted files, and `scfusion run` over a
few corrupted sequences.

What is corrupted, each in a tiny sequence built by tests/sequence_builders.py (16x12 depth):

- a ScanNet depth PNG: truncated, bits flipped, bytes overwritten, inserted or deleted (with the
  chunk CRCs left broken, or recomputed so the damage reaches libpng), the inflated pixel rows
  edited and recompressed, the IHDR header rewritten, the file replaced by random bytes, emptied,
  made a folder or a dangling link;
- a ScanNet per-frame pose .txt, a TUM groundtruth.txt line, a TUM depth.txt line and a Redwood
  .log record: random text and bytes (not UTF-8 too), NaN/inf/huge/odd number spellings, rows and
  columns dropped or repeated, separators and line endings changed, non-rigid matrices (scaled,
  transposed, rows swapped, perturbed), the file missing, a folder or a dangling link;
- the ScanNet intrinsic_depth.txt in the same ways, and the `--intrinsics fx,fy,cx,cy` text (TUM
  and Redwood have no intrinsics file: that option is theirs).

The contract asserted (the issue: "either a skip with a reason or a one-line error, never a
traceback, never a partial map file"):

- a damaged frame is either yielded, with float32 (H, W) depth of the sequence's size, finite and
  >= 0, and a finite rigid 4x4 pose, or skipped: counted under one of the `SkipReason` values and
  warned about in one line naming its file. The other frames are yielded exactly as written (the
  builders' depth and poses). Where the damage leaves a well-formed value (a still-rigid pose, an
  intact PNG that Pillow decodes to a 16x12 16-bit image) the frame must be yielded with exactly
  that value, and a yielded image must be what Pillow decodes; where the damage leaves none (no
  matrix of numbers, no pose within 20 ms) the frame must be skipped.
- damaged intrinsics either open with exactly the file's finite, positive-focal matrix, or raise a
  UserError whose message is one line naming the file. Nothing else is ever raised.
- `scfusion run SEQ --no-completion` on a damaged sequence either exits 0 with the damaged frames
  counted as skipped and a loadable map.npz and run.json, or (when no frame is usable) exits 2 with
  one `error:` line last on stderr and leaves no map.npz / map_state.npz anywhere under --out.
  Neither ever prints a traceback.

The fuzzing found seven ways the readers broke this contract (NaN timestamps in TUM's
groundtruth.txt and depth.txt, a damaged Redwood record header or a row that read as one, line
breaks in the --intrinsics text, libpng's own stderr lines for a damaged PNG with intact CRCs,
numpy's overflow warning for huge pose entries, and cv2.error for a PNG header asking for
gigabytes); each is fixed and has a regression test at the end of this file. Left out of the
strategies: PNG sides between 41 and 1e6 pixels (slow to fuzz, not a contract case) and special
files (a FIFO would block the reader).

Examples are derandomized (the same ones on every run) and kept few enough for the file to run in
well under a minute; `pytest --hypothesis-show-statistics` shows which skip reasons they reached.
"""

from __future__ import annotations

import contextlib
import io
import json
import locale
import logging
import math
import os
import struct
import subprocess
import sys
import tempfile
import warnings as python_warnings
import zlib
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, assume, event, example, given, note, settings
from hypothesis import strategies as st
from PIL import Image

from scfusion_ti.cli_support import parse_intrinsics
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.registry import open_source
from scfusion_ti.sensor.skips import SkipReason
from sequence_builders import (
    HEIGHT,
    SCANNET_INTRINSICS,
    WIDTH,
    build_redwood,
    build_scannet,
    build_tum,
    camera_pose,
    raw_depth,
    tum_line,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
TUM_TIMES = (1.0, 2.0, 3.0, 4.0)
TUM_FOLDER = "rgbd_dataset_freiburg1_fuzz"
SKIP_REASONS = frozenset(value for name, value in vars(SkipReason).items() if name.isupper())
POSE_REASONS = frozenset({SkipReason.NO_POSE, SkipReason.BAD_POSE, SkipReason.LOST_TRACKING})
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Reader properties are cheap (milliseconds an example); derandomized so CI sees the same examples.
FUZZ = settings(
    max_examples=120, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


# --- helpers ---------------------------------------------------------------------------------


@contextlib.contextmanager
def fresh_dir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="fuzz-") as folder:
        yield Path(folder)


@contextlib.contextmanager
def logged_warnings() -> Iterator[list[str]]:
    """The messages of the WARNING (and above) records of the `scfusion` logger while inside."""
    messages: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            messages.append(record.getMessage())

    handler = Keep(level=logging.WARNING)
    logger = logging.getLogger("scfusion")
    logger.addHandler(handler)
    try:
        yield messages
    finally:
        logger.removeHandler(handler)


def place(path: Path, content: bytes | str) -> None:
    """Write `content` at `path` (replacing a file), or make it one of the special files: 'missing',
    'directory', 'dangling_link' (a symlink to nothing)."""
    if path.is_symlink() or path.is_file():
        path.unlink()
    if content == "missing":
        return
    if content == "directory":
        path.mkdir()
    elif content == "dangling_link":
        path.symlink_to(path.parent / "nothing-here")
    else:
        assert isinstance(content, bytes)
        path.write_bytes(content)


def _clear(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        path.rmdir()


@contextlib.contextmanager
def damaged(path: Path, content: bytes | str) -> Iterator[None]:
    """`place` the content at `path` while inside, then put the original file back: the sequences are
    built once per module (building one for every example would take most of the time)."""
    original = path.read_bytes()
    try:
        _clear(path)
        place(path, content)
        yield
    finally:
        _clear(path)
        path.write_bytes(original)


@pytest.fixture(scope="module")
def scannet(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, np.ndarray]]:
    """Four intact ScanNet frames 0-3: the folder and the poses written."""
    root = tmp_path_factory.mktemp("scannet")
    return root, build_scannet(root, numbers=(0, 1, 2, 3), lost=())


@pytest.fixture(scope="module")
def tum(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[float, np.ndarray]]:
    root = tmp_path_factory.mktemp("tum") / TUM_FOLDER
    return root, build_tum(root, list(TUM_TIMES), list(TUM_TIMES))


@pytest.fixture(scope="module")
def redwood(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[np.ndarray]]:
    root = tmp_path_factory.mktemp("redwood")
    return root, build_redwood(root, count=4)


def as_text(data: bytes) -> str:
    """What `Path.read_text(errors='replace')` makes of these bytes."""
    return io.TextIOWrapper(io.BytesIO(data), encoding=locale.getpreferredencoding(False), errors="replace").read()


def number_rows(text: str) -> np.ndarray | None:
    """The matrix of the non-blank lines of whitespace-separated numbers, None if not one."""
    rows = [line.split() for line in text.splitlines() if line.strip()]
    if not rows or len({len(row) for row in rows}) != 1:
        return None
    try:
        return np.array([[float(value) for value in row] for row in rows], dtype=np.float64)
    except ValueError:
        return None


def rigid_error(pose: np.ndarray) -> float:
    """How far a finite 4x4 is from a rigid transform (orthonormality, det, last row); inf if not finite."""
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return math.inf
    rotation = pose[:3, :3]
    with np.errstate(all="ignore"):
        errors = (
            np.abs(rotation.T @ rotation - np.eye(3)).max(),
            abs(np.linalg.det(rotation) - 1.0),
            np.abs(pose[3] - (0, 0, 0, 1)).max(),
        )
    return float(max(errors)) if np.all(np.isfinite(errors)) else math.inf


def expected_depth(number: int, scale: float = 1000.0) -> np.ndarray:
    return raw_depth(number).astype(np.float32) / np.float32(scale)


def check_usable_frame(frame) -> None:
    """What any yielded frame must be, whatever its files held."""
    depth = frame.depth
    assert depth.dtype == np.float32 and depth.shape == (HEIGHT, WIDTH), (depth.dtype, depth.shape)
    assert np.all(np.isfinite(frame.depth)) and np.all(frame.depth >= 0)
    pose = np.asarray(frame.pose)
    assert pose.shape == (4, 4) and np.all(np.isfinite(pose)), pose
    assert rigid_error(pose) <= 1.1e-3, pose  # the readers' tolerance is 1e-3
    assert np.all(np.isfinite(frame.intrinsics)) and frame.intrinsics[0, 0] > 0 and frame.intrinsics[1, 1] > 0
    assert math.isfinite(frame.timestamp), frame.timestamp


def check_skips(reader, warnings: list[str], count: int, reasons: frozenset[str], names: tuple[Path, ...]) -> None:
    """`count` frames skipped, each under one of `reasons`, each warned about once in one line naming
    one of `names`."""
    assert reader.skipped.total == count, dict(reader.skipped.reasons)
    for reason in reader.skipped.reasons:
        event(f"skipped: {reason}")  # what the examples ran into: pytest --hypothesis-show-statistics
    if count == 0:
        event("nothing skipped")
    assert set(reader.skipped.reasons) <= reasons, dict(reader.skipped.reasons)
    skipping = [message for message in warnings if message.startswith("skipping ")]
    assert len(skipping) == count, warnings
    for message in skipping:
        assert len(message.splitlines()) == 1, repr(message)
        assert any(message.startswith(f"skipping {name}: ") for name in names), (message, names)


# --- strategies: numbers and matrices as text --------------------------------------------------

ODD_NUMBERS = (
    "nan", "NaN", "-nan", "inf", "-inf", "+inf", "Infinity", "-Infinity", "1e400", "-1e400", "1e308",
    "-1e308", "1e300", "1e-320", "0", "-0", "1_0", "0x10", "1.0.0", "e5", "--1", ".", "+", "١", "1,5",
    "one", "", "\u00a0", "\x00", "\ufffd",
)
SEPARATORS = (" ", "  ", "\t", ",", ", ", " , ", "\u00a0", "\x0b")
LINE_ENDS = ("\n", "\r\n", "\r", "\n\n", "\n \n", "\x0c", "\u2028")
DELTAS = (1e-9, -1e-7, 1e-5, 5e-4, -2e-3, 0.05, -1.0, 7.0, 1e6, -1e300)


def format_value(value: float, style: str) -> str:
    return {"fixed": f"{value:.9f}", "repr": repr(float(value)), "g": f"{value:g}", "e": f"{value:.3e}"}[style]


@st.composite
def matrix_text(draw: st.DrawFn, base: np.ndarray, gentle: bool = False) -> str:
    """`base` written as text after a few numeric edits (non-rigid, huge, perturbed) and text edits
    (odd tokens, rows or columns dropped or repeated, other separators and line endings); `gentle`:
    only other spellings, separators and line endings, and perturbations within the tolerance."""
    matrix = np.array(base, dtype=np.float64)
    if gentle:
        i, j = draw(st.integers(0, matrix.shape[0] - 1)), draw(st.integers(0, matrix.shape[1] - 1))
        matrix[i, j] += draw(st.sampled_from((0.0, 1e-9, -1e-6, 1e-5)))
        if matrix.shape == (4, 4):
            matrix[:3, 3] += draw(st.sampled_from((0.0, 1e-3, -250.0, 1e12)))  # any translation is legal
    for _ in range(0 if gentle else draw(st.integers(0, 3))):
        op = draw(st.sampled_from(("perturb", "scale", "transpose", "swap_rows", "negate_column", "none")))
        i, j = draw(st.integers(0, matrix.shape[0] - 1)), draw(st.integers(0, matrix.shape[1] - 1))
        if op == "perturb":
            matrix[i, j] += draw(st.sampled_from(DELTAS))
        elif op == "scale":
            matrix[:3, :3] *= draw(st.sampled_from((0.0, 0.5, 1.0005, 2.0, -1.0, 1e200)))
        elif op == "transpose":
            matrix = matrix.T.copy()
        elif op == "swap_rows":
            matrix[[i, j]] = matrix[[j, i]]
        elif op == "negate_column":
            matrix[:, j] *= -1.0
    style = draw(st.sampled_from(("fixed", "repr", "g", "e")))
    rows = [[format_value(value, style) for value in row] for row in matrix]
    for _ in range(0 if gentle else draw(st.integers(0, 3))):
        op = draw(st.sampled_from(("token", "drop_row", "repeat_row", "drop_column", "add_column", "none")))
        if not rows:
            break
        i = draw(st.integers(0, len(rows) - 1))
        if op == "token" and rows[i]:
            rows[i][draw(st.integers(0, len(rows[i]) - 1))] = draw(st.sampled_from(ODD_NUMBERS))
        elif op == "drop_row":
            del rows[i]
        elif op == "repeat_row":
            rows.insert(i, list(rows[i]))
        elif op == "drop_column" and rows[i]:
            del rows[i][draw(st.integers(0, len(rows[i]) - 1))]
        elif op == "add_column":
            rows[i].append(draw(st.sampled_from(("0", "1", "nan", "x"))))
    separator = draw(st.sampled_from((" ", "  ", "\t", "\u00a0") if gentle else SEPARATORS))
    line_end = draw(st.sampled_from(LINE_ENDS))
    return line_end.join(separator.join(row) for row in rows) + draw(st.sampled_from(("", line_end, "  \n", "\n#")))


NUMBERISH = "0123456789.-+eE naifINF\t\n\r,#"


def text_file(base: np.ndarray) -> st.SearchStrategy[bytes | str]:
    """The bytes of a damaged matrix text file, or a special file (see `place`)."""
    return st.one_of(
        matrix_text(base, gentle=True).map(lambda text: text.encode("utf-8")),
        matrix_text(base).map(lambda text: text.encode("utf-8")),
        matrix_text(base).map(lambda text: text.encode("utf-16")),  # a BOM and NULs
        st.text(alphabet=NUMBERISH, max_size=120).map(str.encode),
        st.text(max_size=80).map(lambda text: text.encode("utf-8", "surrogatepass")),
        st.binary(max_size=160),
        st.sampled_from((b"", b"\n\n", b"\xff\xfe\x00", "missing", "directory", "dangling_link")),
    )


# --- 1. depth PNG bytes --------------------------------------------------------------------


def png_chunks(data: bytes) -> list[tuple[int, int, bytes]]:
    """(offset, payload length, type) of each complete chunk after the signature."""
    chunks, offset = [], len(PNG_SIGNATURE)
    while offset + 12 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset : offset + 8])
        if offset + 12 + length > len(data):
            break
        chunks.append((offset, length, kind))
        offset += 12 + length
    return chunks


def chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def fix_crcs(data: bytes) -> bytes:
    """The same bytes with the CRC of every complete chunk recomputed."""
    fixed = bytearray(data)
    for offset, length, _kind in png_chunks(data):
        end = offset + 8 + length
        fixed[end : end + 4] = struct.pack(">I", zlib.crc32(bytes(fixed[offset + 4 : end])))
    return bytes(fixed)


def apply_edits(data: bytes, edits: list[tuple], start: int = 0) -> bytes:
    """Byte edits at positions (taken modulo the span from `start` to the end)."""
    out = bytearray(data)
    for edit in edits:
        span = max(len(out) - start, 1)
        at = start + edit[1] % span
        if edit[0] == "truncate":
            del out[at:]
        elif edit[0] == "flip" and at < len(out):
            out[at] ^= 1 << edit[2]
        elif edit[0] == "overwrite":
            out[at : at + len(edit[2])] = edit[2]
        elif edit[0] == "insert":
            out[at:at] = edit[2]
        elif edit[0] == "delete":
            del out[at : at + edit[2]]
    return bytes(out)


POSITIONS = st.integers(0, 1 << 16)
BYTE_EDITS = st.lists(
    st.one_of(
        st.tuples(st.just("truncate"), POSITIONS),
        st.tuples(st.just("flip"), POSITIONS, st.integers(0, 7)),
        st.tuples(st.just("overwrite"), POSITIONS, st.binary(min_size=1, max_size=8)),
        st.tuples(st.just("insert"), POSITIONS, st.binary(min_size=1, max_size=16)),
        st.tuples(st.just("delete"), POSITIONS, st.integers(1, 32)),
    ),
    min_size=1,
    max_size=4,
)
# Width and height either small or past the reader's limit: nothing here asks for a large allocation
# (test_a_huge_png_header_is_a_skip covers one that would).
SIDES = st.one_of(st.integers(0, 40), st.sampled_from((WIDTH, HEIGHT, 1_000_001, 2**31 - 1, 2**32 - 1)))
PNG_DAMAGE = st.one_of(
    st.tuples(st.just("edits"), BYTE_EDITS),  # CRCs left as they are: caught before decoding
    st.tuples(st.just("edits_crc_fixed"), BYTE_EDITS),  # past the check, into libpng (IHDR kept)
    st.tuples(st.just("pixels"), BYTE_EDITS),  # inflated rows edited, recompressed, valid chunks
    st.tuples(
        st.just("header"), SIDES, SIDES, st.sampled_from((1, 2, 4, 7, 8, 16, 32)),  # width, height, bit depth
        st.sampled_from((0, 1, 2, 3, 4, 5, 6)),  # colour type (1 and 5 are not PNG's)
        st.integers(0, 2),
    ),
    # Intact PNGs of another kind: another size, 8-bit, colour, alpha.
    st.tuples(st.just("other_image"), st.integers(1, 40), st.integers(1, 40), st.sampled_from((1, 3, 4)),
              st.sampled_from(("uint8", "uint16")), st.integers(0, 2**32 - 1)),
    st.tuples(st.just("replace"), st.binary(max_size=300)),
    st.tuples(st.just("after_signature"), st.binary(max_size=300)),
    st.tuples(st.sampled_from(("empty", "directory", "dangling_link", "trailing_garbage"))),
)


def damage_png(data: bytes, damage: tuple) -> bytes | str:
    kind = damage[0]
    if kind == "edits":
        return apply_edits(data, damage[1])
    if kind == "edits_crc_fixed":
        return fix_crcs(apply_edits(data, damage[1], start=8 + 25))  # after the signature and IHDR
    if kind == "pixels":
        chunks = png_chunks(data)
        ihdr = next(data[o : o + 12 + n] for o, n, k in chunks if k == b"IHDR")
        idat = b"".join(data[o + 8 : o + 8 + n] for o, n, k in chunks if k == b"IDAT")
        rows = apply_edits(zlib.decompress(idat), damage[1])
        return PNG_SIGNATURE + ihdr + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")
    if kind == "header":
        width, height, bit_depth, colour, interlace = damage[1:]
        ihdr = chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, interlace))
        return data[:8] + ihdr + data[8 + 25 :]
    if kind == "other_image":
        height, width, channels, dtype, seed = damage[1:]
        shape = (height, width) if channels == 1 else (height, width, channels)
        pixels = np.random.default_rng(seed).integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
        ok, encoded = cv2.imencode(".png", pixels)
        assert ok
        return encoded.tobytes()
    if kind == "replace":
        return damage[1]
    if kind == "after_signature":
        return PNG_SIGNATURE + damage[1]
    if kind == "empty":
        return b""
    if kind == "trailing_garbage":
        return data + b"\x00garbage after IEND\xff"
    return kind  # directory, dangling_link


def intact_png(data: bytes) -> bool:
    """Whether the bytes are a signature and complete chunks with intact CRCs up to an IEND."""
    if not data.startswith(PNG_SIGNATURE):
        return False
    for offset, length, kind in png_chunks(data):
        end = offset + 8 + length
        if struct.unpack(">I", data[end : end + 4])[0] != zlib.crc32(data[offset + 4 : end]):
            return False
        if kind == b"IEND":
            return True
    return False


def other_decoder(data: bytes) -> np.ndarray | None:
    """The image Pillow decodes from these bytes (a decoder independent of OpenCV/libpng's use here)."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            if image.mode not in ("I;16", "I;16B", "I"):
                return None
            return np.array(image).astype(np.int64)
    except Exception:  # noqa: BLE001 - any refusal by the other decoder
        return None


@FUZZ
@given(target=st.sampled_from((0, 1, 2, 3)), damage=PNG_DAMAGE)
@example(target=1, damage=("edits", [("truncate", 100)]))
@example(target=0, damage=("pixels", [("overwrite", 1, b"\xff\xff")]))
@example(target=3, damage=("header", 8, 6, 16, 0, 0))
@example(target=2, damage=("other_image", HEIGHT, WIDTH, 1, "uint16", 7))  # another depth image: legal
@example(target=2, damage=("other_image", HEIGHT, WIDTH, 3, "uint16", 7))
def test_damaged_depth_png_is_read_or_skipped(scannet, target: int, damage: tuple) -> None:
    root, poses = scannet
    path = root / "depth" / f"{target}.png"
    content = damage_png(path.read_bytes(), damage)
    with damaged(path, content), logged_warnings() as warnings:
        reader = open_source(root)
        frames = list(reader)
    by_index = {frame.index: frame for frame in frames}
    others = [number for number in range(4) if number != target]
    assert set(by_index) - {target} == set(others), sorted(by_index)
    for number in others:  # untouched frames: exactly what was written
        np.testing.assert_allclose(by_index[number].depth, expected_depth(number), rtol=1e-6)
        np.testing.assert_allclose(by_index[number].pose, poses[number], atol=1e-8)
        np.testing.assert_allclose(by_index[number].intrinsics, SCANNET_INTRINSICS)
    decoded = other_decoder(content) if isinstance(content, bytes) else None
    note(f"Pillow decodes it: {decoded is not None}")
    if target in by_index:
        frame = by_index[target]
        check_usable_frame(frame)
        np.testing.assert_allclose(frame.pose, poses[target], atol=1e-8)
        assert decoded is not None, "OpenCV gave an image from bytes that Pillow refuses (a partial image?)"
        np.testing.assert_allclose(frame.depth, decoded.astype(np.float32) / np.float32(1000.0), rtol=1e-6)
        check_skips(reader, warnings, 0, frozenset(), ())
    else:
        # An intact PNG that another decoder reads as a whole (H, W) 16-bit image is not to be skipped.
        readable = decoded is not None and decoded.shape == (HEIGHT, WIDTH) and intact_png(content)
        assert not readable, "a readable depth image was skipped"
        check_skips(reader, warnings, 1, SKIP_REASONS - POSE_REASONS, (path,))


# --- 2. pose text: ScanNet pose files, TUM groundtruth.txt and depth.txt, Redwood .log --------


def check_damaged_pose(frame, reader, warnings, parsed: np.ndarray | None, names: tuple[Path, ...]) -> None:
    """The damaged frame: yielded with exactly a still-rigid parsed matrix, or skipped for its pose."""
    error = rigid_error(parsed) if parsed is not None and parsed.shape == (4, 4) else math.inf
    note(f"parsed: {parsed!r}, rigid error {error}")
    if frame is not None:
        check_usable_frame(frame)
        assert parsed is not None and error <= 1.1e-3
        np.testing.assert_array_equal(frame.pose, parsed)
        check_skips(reader, warnings, 0, frozenset(), ())
    else:
        assert error > 1e-4, "a rigid pose was refused"
        inf = parsed is not None and parsed.shape == (4, 4) and bool(np.isinf(parsed).any())
        check_skips(reader, warnings, 1, frozenset({SkipReason.LOST_TRACKING if inf else SkipReason.BAD_POSE,
                                                    SkipReason.NO_POSE}), names)


@FUZZ
@given(target=st.sampled_from((0, 1, 2, 3)), content=text_file(camera_pose(1)))
@example(target=1, content=b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
@example(target=1, content="directory")
@example(target=2, content="missing")
@example(target=0, content=b"1\t0\t0\t1e300\r\n0 1 0 -1e300\r\n\r\n0 0 1 0\r\n0 0 0 1")  # far, CRLF, tabs: legal
@example(target=3, content=b"1.0000001 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\n\n")  # within tolerance
@example(target=3, content=b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n-inf -inf -inf -inf\n")  # a fifth row
def test_damaged_scannet_pose_file_is_read_or_skipped(scannet, target: int, content: bytes | str) -> None:
    root, poses = scannet
    pose_path, depth_path = root / "pose" / f"{target}.txt", root / "depth" / f"{target}.png"
    with damaged(pose_path, content), logged_warnings() as warnings:
        reader = open_source(root)
        frames = {frame.index: frame for frame in reader}
    for number in {0, 1, 2, 3} - {target}:
        np.testing.assert_allclose(frames[number].pose, poses[number], atol=1e-8)
        np.testing.assert_allclose(frames[number].depth, expected_depth(number), rtol=1e-6)
    parsed = number_rows(as_text(content)) if isinstance(content, bytes) else None
    frame = frames.get(target)
    if frame is not None:
        np.testing.assert_allclose(frame.depth, expected_depth(target), rtol=1e-6)
    if content == "missing":
        assert frame is None and dict(reader.skipped.reasons) == {SkipReason.NO_POSE: 1}
    check_damaged_pose(frame, reader, warnings, parsed, (pose_path, depth_path))


def data_line_times(text: str) -> list[float]:
    """The timestamps of the data lines (not blank, not '#') of a TUM text whose first field is a number."""
    times = []
    for line in text.splitlines():
        fields = line.split()
        if fields and not line.startswith("#"):
            with contextlib.suppress(ValueError):
                times.append(float(fields[0]))
    return times


def floats_or_none(fields: list[str]) -> list[float] | None:
    try:
        return [float(field) for field in fields]
    except ValueError:
        return None


@st.composite
def tum_pose_line(draw: st.DrawFn, timestamp: float, pose: np.ndarray) -> str:
    """TUM's "t tx ty tz qx qy qz qw", damaged."""
    fields = tum_line(timestamp, pose).split()
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(("time", "token", "quaternion", "drop", "add", "comment", "indent")))
        if op == "time" and fields and (values := floats_or_none(fields[:1])):
            delta = draw(st.sampled_from((0.0, 0.005, -0.015, 0.025, -0.5, 1.0, -1.0, 1e9)))
            fields[0] = f"{values[0] + delta:.6f}"
        elif op == "token" and fields:
            fields[draw(st.integers(0, len(fields) - 1))] = draw(st.sampled_from(ODD_NUMBERS))
        elif op == "quaternion" and len(fields) == 8 and (values := floats_or_none(fields[4:8])):
            factor = draw(st.sampled_from((1.004, 1.5, 0.0, -1.0, 1e200)))
            fields[4:8] = [repr(value * factor) for value in values]
        elif op == "drop" and fields:
            del fields[draw(st.integers(0, len(fields) - 1))]
        elif op == "add":
            fields.insert(draw(st.integers(0, len(fields))), draw(st.sampled_from(("0", "1", "x", "nan"))))
        elif op == "comment":
            fields.insert(0, "#")
        elif op == "indent":
            fields.insert(0, "")
    return draw(st.sampled_from(SEPARATORS[:5])).join(fields)


@st.composite
def tum_groundtruth_damage(draw: st.DrawFn) -> tuple[int, str]:
    """Which pose line is replaced, and by what (several lines, or none, at times)."""
    target = draw(st.sampled_from(range(len(TUM_TIMES))))
    line = draw(st.one_of(
        tum_pose_line(TUM_TIMES[target], camera_pose(target)),
        st.text(alphabet=NUMBERISH, max_size=80),
        st.text(max_size=60),
        st.binary(max_size=80).map(as_text),
        st.just(""),
    ))
    return target, line


@contextlib.contextmanager
def line_replaced(path: Path, number: int, text: str) -> Iterator[None]:
    """The file with its line `number` (0-based) replaced by `text` while inside."""
    lines = path.read_text().splitlines()
    lines[number] = text
    with damaged(path, ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")):
        yield


@FUZZ
@given(case=tum_groundtruth_damage())
@example(case=(2, "4.000000 0 0 0 0 0 0 1"))  # a second pose at frame 4.0's time
@example(case=(1, "2.015 0 0 0 0 0 0 1"))  # within 20 ms: a usable pose
@example(case=(0, "1.0 0 0 0 0 0 0 1\n1.019 0 0 0 0 1 0 0"))
@example(case=(2, "3.0 0 0 0 1 1 0 0"))  # not a unit quaternion: not a rotation
def test_damaged_tum_groundtruth_line_is_read_or_skipped(tum, case: tuple[int, str]) -> None:
    root, poses = tum
    target, line = case
    times = data_line_times(line)  # of the damaged text's lines, as a TUM reader should see them
    with line_replaced(root / "groundtruth.txt", 2 + target, line), logged_warnings() as warnings:
        reader = open_source(root)
        frames = {frame.timestamp: frame for frame in reader}
    assert set(frames) <= set(TUM_TIMES)
    for k, t in enumerate(TUM_TIMES):
        frame = frames.get(t)
        if frame is not None:
            check_usable_frame(frame)
            np.testing.assert_allclose(frame.depth, expected_depth(k, 5000.0), rtol=1e-6)
        if k != target and not any(s == t for s in times):  # its own, intact line is the nearest
            assert frame is not None, dict(reader.skipped.reasons)
            np.testing.assert_allclose(frame.pose, poses[t], atol=1e-6)
    if not any(abs(s - TUM_TIMES[target]) <= 0.021 for s in times):  # (the other lines are 1 s away)
        assert TUM_TIMES[target] not in frames, "given a pose from more than 20 ms away"
    depth_names = tuple(root / f"depth/{t:.6f}.png" for t in TUM_TIMES)
    check_skips(reader, warnings, len(TUM_TIMES) - len(frames), POSE_REASONS, depth_names)


@st.composite
def tum_depth_line(draw: st.DrawFn) -> str:
    """depth.txt's "t depth/t.png" of frame 2.0, damaged: another time, another or no file, odd tokens."""
    fields = [f"{TUM_TIMES[1]:.6f}", f"depth/{TUM_TIMES[1]:.6f}.png"]
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(("time", "name", "token", "drop", "add")))
        if op == "time" and fields and (values := floats_or_none(fields[:1])):
            fields[0] = f"{values[0] + draw(st.sampled_from((0.005, -0.015, 0.025, 1.0, -1.0, 1e9))):.6f}"
        elif op == "name" and len(fields) > 1:
            fields[1] = draw(st.sampled_from((
                f"depth/{TUM_TIMES[3]:.6f}.png", "depth/missing.png", "depth", "groundtruth.txt", "depth.txt",
                "rgb/1.png", "../outside.png",
            )) | st.text(alphabet="abcxyz019._-", min_size=1, max_size=12))
        elif op == "token" and fields:
            fields[draw(st.integers(0, len(fields) - 1))] = draw(st.sampled_from(ODD_NUMBERS[:20]))
        elif op == "drop" and fields:
            del fields[draw(st.integers(0, len(fields) - 1))]
        elif op == "add":
            fields.append(draw(st.sampled_from(("x", "1.0", "depth/1.000000.png"))))
    return " ".join(fields)


def depth_list_names(text: str) -> list[str]:
    return [line.split()[1] for line in text.splitlines() if len(line.split()) > 1 and not line.startswith("#")]


@FUZZ
@given(line=st.one_of(
    tum_depth_line(), st.text(alphabet=NUMBERISH + "/dpth", max_size=60), st.binary(max_size=60).map(as_text),
))
@example(line="2.000000 depth/4.000000.png")  # frame 2.0's time, frame 4.0's image: legal
@example(line="1.015000 depth/2.000000.png")  # frame 1.0's pose is 15 ms away: legal
def test_damaged_tum_depth_list_line_is_read_or_skipped(tum, line: str) -> None:
    root, poses = tum
    depth_list = root / "depth.txt"
    with line_replaced(depth_list, 2 + 1, line), logged_warnings() as warnings:
        names = depth_list_names(depth_list.read_text(errors="replace"))
        try:
            reader = open_source(root)
        except UserError as error:  # only if the damage left no depth frame at all: not here
            pytest.fail(f"three depth lines are intact, yet: {error}")
        frames = list(reader)
    for k in (0, 2, 3):  # the intact lines' frames, as written
        t = TUM_TIMES[k]
        matching = [f for f in frames if f.timestamp == t and np.allclose(f.depth, expected_depth(k, 5000.0))]
        assert matching, f"frame {t} is missing or changed"
        np.testing.assert_allclose(matching[0].pose, poses[t], atol=1e-6)
    for frame in frames:  # any frame: a usable one, whose pose is the one within 20 ms of its time
        check_usable_frame(frame)
        near = [t for t in TUM_TIMES if abs(t - frame.timestamp) <= 0.02 + 1e-9]
        assert any(np.allclose(frame.pose, poses[t], atol=1e-6) for t in near), frame.timestamp
    check_skips(reader, warnings, len(reader) - len(frames), SKIP_REASONS, tuple(root / name for name in names))


def looks_like_log_header(line: str) -> bool:
    """What the Redwood reader takes for a record's "id id next_id" line."""
    fields = line.split()
    return len(fields) == 3 and all(field.lstrip("-").isdigit() for field in fields)


REDWOOD_ROWS = st.one_of(
    matrix_text(camera_pose(1), gentle=True),
    matrix_text(camera_pose(1)),
    st.text(alphabet=NUMBERISH, max_size=120),
    st.text(max_size=60),
    st.binary(max_size=120).map(as_text),
    st.just(""),
)


@FUZZ
@given(target=st.sampled_from((0, 1, 2, 3)), rows=REDWOOD_ROWS)
@example(target=1, rows="1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1")
@example(target=3, rows="")
@example(target=0, rows="1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 0 0 1")  # a line too many: ignored, warned
@example(target=2, rows="1 0 0 0\n0 1 0 0\n0 0 1 0")  # a row short: the record is refused
def test_damaged_redwood_log_record_is_read_or_skipped(redwood, target: int, rows: str) -> None:
    root, poses = redwood
    # A line that reads as a header may start a record (read_log's rule): the regression tests at the
    # end cover those; here the record is its header and the next four lines, the rest ignored.
    assume(not any(looks_like_log_header(line) for line in rows.splitlines()))
    log_path = root / "trajectory.log"
    lines = log_path.read_text().splitlines()
    lines[5 * target + 1 : 5 * target + 5] = [rows]  # each record: a header line and four rows
    with damaged(log_path, ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")), logged_warnings() as warnings:
        reader = open_source(root)
        frames = {frame.index: frame for frame in reader}
    for number in {0, 1, 2, 3} - {target}:
        assert number in frames, dict(reader.skipped.reasons)
        np.testing.assert_allclose(frames[number].pose, poses[number], atol=1e-8)
        np.testing.assert_allclose(frames[number].depth, expected_depth(number), rtol=1e-6)
    if target in frames:
        np.testing.assert_allclose(frames[target].depth, expected_depth(target), rtol=1e-6)
    record_lines = [line for line in as_text(rows.encode("utf-8", "surrogatepass")).splitlines() if line.split()]
    parsed = number_rows("\n".join(record_lines[:4]))
    check_damaged_pose(frames.get(target), reader, warnings, parsed, (root / "depth" / f"{target:05d}.png",))


# --- 3. intrinsics ---------------------------------------------------------------------------


def scannet_intrinsic_4x4() -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = SCANNET_INTRINSICS
    return matrix


def focal_edited(axis: int, value: str) -> bytes:
    rows = [[f"{v:.9f}" for v in row] for row in scannet_intrinsic_4x4()]
    rows[axis][axis] = value
    return "\n".join(" ".join(row) for row in rows).encode()


INTRINSICS_FILE = st.one_of(
    text_file(scannet_intrinsic_4x4()),
    matrix_text(SCANNET_INTRINSICS).map(str.encode),  # the 3x3 form is accepted too
    st.builds(focal_edited, st.sampled_from((0, 1)), st.sampled_from(ODD_NUMBERS[:14] + ("-20", "1e-300"))),
)


@FUZZ
@given(content=INTRINSICS_FILE)
@example(content=b"20 0 7.5\n0 21 5.5\n0 0 1\n")
@example(content=b"20 0 7.5 0\n0 21 5.5\n0 0 1 0\n0 0 0 1\n")  # ragged rows
@example(content="directory")
@example(content=focal_edited(1, "-20"))
@example(content=focal_edited(0, "0"))
def test_damaged_scannet_intrinsics_open_or_fail_in_one_line(scannet, content: bytes | str) -> None:
    root, _ = scannet
    path = root / "intrinsic" / "intrinsic_depth.txt"
    matrix = number_rows(as_text(content)) if isinstance(content, bytes) else None
    usable = (
        matrix is not None and matrix.shape in ((4, 4), (3, 3)) and bool(np.all(np.isfinite(matrix[:3, :3])))
        and matrix[0, 0] > 0 and matrix[1, 1] > 0
    )
    note(f"parsed: {matrix!r}, usable: {usable}")
    with damaged(path, content):
        try:
            reader = open_source(root)
        except UserError as error:
            message = str(error)
            assert not usable, f"usable intrinsics refused: {message}"
            assert len(message.splitlines()) == 1 and str(path) in message, repr(message)
            event(f"refused: {message.split(': ', 1)[1].split(' (')[0]}")
            return
        frame = next(iter(reader))
    event("opened")
    assert usable, f"unusable intrinsics accepted: {reader.intrinsics}"
    np.testing.assert_array_equal(reader.intrinsics, matrix[:3, :3])
    np.testing.assert_array_equal(frame.intrinsics, matrix[:3, :3])


INTRINSICS_OPTION = st.one_of(
    st.lists(st.floats(-1e4, 1e4).map(repr), min_size=4, max_size=4).map(", ".join),
    st.lists(
        st.one_of(st.sampled_from(ODD_NUMBERS), st.floats(allow_nan=True, allow_infinity=True).map(repr)),
        min_size=0, max_size=6,
    ).map(",".join),
    st.text(alphabet=NUMBERISH.replace("\n", "").replace("\r", ""), max_size=40),
    st.text(max_size=30),
)


@FUZZ
@given(text=INTRINSICS_OPTION)
@example(text="525,525,319.5,239.5")
@example(text="525, 525 ,319.5,1e400")
@example(text="525,-1,319.5,239.5")
def test_intrinsics_option_text_is_used_or_refused_in_one_line(text: str) -> None:
    values = floats_or_none([field.strip() for field in text.split(",")]) or []
    usable = len(values) == 4 and all(math.isfinite(v) for v in values) and values[0] > 0 and values[1] > 0
    try:
        options = ReaderOptions(intrinsics=parse_intrinsics(text))
    except UserError as error:
        message = str(error)
        assert not usable, f"usable --intrinsics refused: {message}"
        assert len(message.splitlines()) == 1 and message.startswith("--intrinsics"), repr(message)
        event("refused")
        return
    event("used")
    assert usable, f"unusable --intrinsics accepted: {options.intrinsics}"
    assert options.intrinsics == tuple(values)


# --- 4. the command line ---------------------------------------------------------------------


def scfusion(*args: str) -> subprocess.CompletedProcess:
    """The console script in a fresh process, as users run it (tests/test_run_command.py does the same)."""
    return subprocess.run(
        [sys.executable, "-m", "runners.cli", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300,
        env={**os.environ, "COLUMNS": "200"},
    )


LOG_LINE_PREFIXES = ("DEBUG: ", "INFO: ", "WARNING: ")
CLI_DAMAGE = st.one_of(
    st.tuples(st.just("depth"), BYTE_EDITS.map(lambda edits: ("edits", edits))),
    st.tuples(st.just("pose"), st.one_of(st.binary(max_size=100), st.sampled_from((
        b"", b"1 0 0 0\n0 1 0 0\n", b"-inf -inf -inf -inf\n" * 4, b"2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "directory",
    )))),
)


def damage_cli_frame(root: Path, number: int, damage: tuple) -> None:
    if damage[0] == "depth":
        path = root / "depth" / f"{number}.png"
        place(path, damage_png(path.read_bytes(), damage[1]))
    else:
        place(root / "pose" / f"{number}.txt", damage[1])


# Each example is a `scfusion run` of its own (3 to 15 s here, most of it Taichi compiling on the
# success path): the explicit ones cover both outcomes (the error during the frame loop and before
# it); one generated example more, with every frame damaged (the cheaper path); no shrinking.
@settings(max_examples=1, deadline=None, derandomize=True, database=None, phases=(Phase.explicit, Phase.generate),
          suppress_health_check=list(HealthCheck))
@given(damage=CLI_DAMAGE, every_frame=st.just(True))
@example(damage=("depth", ("edits", [("truncate", 120)])), every_frame=False)  # one frame skipped: a run
@example(damage=("depth", ("edits", [("flip", 60, 3)])), every_frame=True)  # nothing usable: an error
@example(damage=("pose", b"1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n"), every_frame=True)  # refused before mapping
@pytest.mark.slow
def test_scfusion_run_on_a_damaged_sequence_skips_or_fails_in_one_line(damage: tuple, every_frame: bool) -> None:
    with fresh_dir() as tmp:
        root, out = tmp / "scan", tmp / "out"
        build_scannet(root, numbers=(0, 1, 2), lost=())
        for number in (0, 1, 2) if every_frame else (1,):
            damage_cli_frame(root, number, damage)
        # What the run should make of it, from the reader itself.
        reader = open_source(root)
        try:
            usable = reader.first_valid_pose() is not None and len(list(reader)) > 0
        except UserError:
            usable = False
        skipped = dict(reader.skipped.reasons)
        done = scfusion("run", str(root), "--no-completion", "--out", str(out), "--no-progress")
        note(f"exit {done.returncode}\nstdout:\n{done.stdout}\nstderr:\n{done.stderr}")
        assert "Traceback" not in done.stdout + done.stderr
        stderr_lines = [line for line in done.stderr.splitlines() if line.strip()]
        partial = sorted(str(p.relative_to(out)) for p in out.rglob("map*.npz")) if out.exists() else []
        event(f"exit {done.returncode}")
        if usable:
            assert done.returncode == 0, done.stderr
            assert all(line.startswith(LOG_LINE_PREFIXES) for line in stderr_lines), stderr_lines
            marker = json.loads((out / "run.json").read_text())
            assert marker["status"] == "complete"
            counts = marker["frames"]
            assert counts["received"] == 3
            assert counts.get("skipped", counts["rejected"]) == sum(skipped.values()), (counts, skipped)
            summary = (out / "summary.md").read_text()
            assert all(reason in summary for reason in skipped), (skipped, summary)
            with np.load(out / "map.npz") as arrays:
                assert "state" in arrays.files and arrays["state"].size > 0
            assert partial == ["map.npz", "map_state.npz"], partial
        else:
            assert done.returncode == 2, done.stderr
            assert stderr_lines and stderr_lines[-1].startswith("error: ") and str(root) in stderr_lines[-1]
            assert all(line.startswith(LOG_LINE_PREFIXES) for line in stderr_lines[:-1]), stderr_lines
            assert partial == [], f"a failed run left map files: {partial}"
            assert not out.exists() or not (out / "run.json").exists()


# --- regressions: what the fuzzing found, each a minimal reproduction --------------------------------


def test_a_nan_groundtruth_time_leaves_the_other_frames_matched() -> None:
    with fresh_dir() as tmp:
        root = tmp / TUM_FOLDER
        build_tum(root, [1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
        lines = (root / "groundtruth.txt").read_text().splitlines()
        lines[3] = "nan 0 0 0 0 0 0 1"  # frame 2.0's pose line
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        # The NaN line is ignored; it once broke the sorted search, so frame 3.0 found no pose either.
        assert [frame.timestamp for frame in open_source(root)] == [1.0, 3.0]


def test_a_nan_depth_time_is_ignored() -> None:
    with fresh_dir() as tmp:
        root = tmp / TUM_FOLDER
        build_tum(root, [1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
        lines = (root / "depth.txt").read_text().splitlines()
        lines[3] = "nan depth/2.000000.png"
        (root / "depth.txt").write_text("\n".join(lines) + "\n")
        # The line is ignored (it was once yielded with timestamp nan and frame 3.0's pose).
        assert [frame.timestamp for frame in open_source(root)] == [1.0, 3.0]


@pytest.mark.parametrize(("line", "text"), [(5, "1 1"), (6, "0 0 1")], ids=["damaged header", "row read as a header"])
def test_a_damaged_redwood_header_moves_no_pose(line: int, text: str) -> None:
    with fresh_dir() as root:
        poses = build_redwood(root, count=3)
        log_path = root / "trajectory.log"
        lines = log_path.read_text().splitlines()
        lines[line] = text  # in record 1 (lines 5-9)
        log_path.write_text("\n".join(lines) + "\n")
        frames = {frame.index: frame for frame in open_source(root)}
        # Matched by position, a damaged header once gave frame 1 frame 2's pose and skipped frame 0,
        # and a row reading "0 0 1" skipped frame 2. Now only frame 1 may go (skipped, never moved).
        for number in (0, 2):
            assert number in frames
            np.testing.assert_allclose(frames[number].pose, poses[number], atol=1e-8)
        assert 1 not in frames or np.allclose(frames[1].pose, poses[1], atol=1e-8)


def test_libpng_prints_nothing_for_damaged_image_data(capfd: pytest.CaptureFixture[str]) -> None:
    with fresh_dir() as root:
        build_scannet(root, numbers=(0, 1), lost=())
        path = root / "depth" / "1.png"
        place(path, damage_png(path.read_bytes(), ("header", 17, 12, 16, 0, 0)))  # rows too short for 17
        capfd.readouterr()
        reader = open_source(root)
        assert [frame.index for frame in reader] == [0] and reader.skipped.total == 1
        # The image data is checked before libpng sees it ("libpng error: bad adaptive filter value").
        assert "libpng" not in capfd.readouterr().err


def test_a_huge_png_header_is_a_skip() -> None:
    # 200 bytes claiming 999999 x 1000 16-bit RGBA: OpenCV would allocate 8 GB before reading a row,
    # and with less memory than that (here an address-space limit) cv2.error escaped read_depth_png.
    script = """
import resource, struct, sys, zlib
from pathlib import Path
import cv2, numpy as np
from scfusion_ti.sensor.depth_png import read_depth_png
from scfusion_ti.sensor.skips import FrameSkip
path = Path(sys.argv[1])
cv2.imwrite(str(path), np.full((12, 16), 1000, np.uint16))
data = path.read_bytes()
header = b"IHDR" + struct.pack(">IIBBBBB", 999999, 1000, 16, 6, 0, 0, 0)
path.write_bytes(data[:8] + struct.pack(">I", 13) + header + struct.pack(">I", zlib.crc32(header)) + data[33:])
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
try:
    read_depth_png(path)
except FrameSkip:
    print("skip")
"""
    with fresh_dir() as tmp:
        done = subprocess.run([sys.executable, "-c", script, str(tmp / "d.png")], cwd=REPO_ROOT, capture_output=True,
                              text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "skip", done.stderr[-2000:]


def test_huge_pose_values_are_refused_without_numpy_warnings(scannet) -> None:
    # is_rigid once overflowed in its matmul: a RuntimeWarning (two stderr lines, or under -W error a
    # traceback). Entries above 1 are refused before any product now.
    root, _ = scannet
    huge = b"1e200 0 0 0\n0 1e200 0 0\n0 0 1e200 0\n0 0 0 1\n"
    with damaged(root / "pose" / "1.txt", huge), python_warnings.catch_warnings():
        python_warnings.simplefilter("error")
        reader = open_source(root)
        assert [frame.index for frame in reader] == [0, 2, 3]
    assert dict(reader.skipped.reasons) == {SkipReason.BAD_POSE: 1}


@pytest.mark.parametrize("text", ["525,525\n319.5,239.5", "\x1e"])
def test_the_intrinsics_error_is_one_line_whatever_the_text(text: str) -> None:
    with pytest.raises(UserError) as caught:
        parse_intrinsics(text)
    assert len(str(caught.value).splitlines()) == 1
