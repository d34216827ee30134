"""ScanNet .sens files (sensor/sens.py, sensor/sens_writer.py): the header and frames against values
written independently (a struct-level encoder here, the ScanNet export of the same frames), lost
tracking, truncated and damaged files, folders holding .sens files, and the issue's target: the same
room as a ScanNet export and as a .sens maps bit for bit alike."""

from __future__ import annotations

import dataclasses
import struct
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.registry import detect_format, open_source
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.sensor.sens import SensReader
from scfusion_ti.sensor.sens_writer import SensWriter, write_sens
from scfusion_ti.sensor.skips import SkipReason
from sequence_builders import HEIGHT, SCANNET_INTRINSICS, WIDTH, build_scannet, camera_pose, raw_depth
from test_cli import WIDE, _table_row
from test_run_command import K, write_room_sequence

LOST = np.full((4, 4), -np.inf)


def warnings_of(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [record.getMessage() for record in caplog.records if record.levelname == "WARNING"]


def f32(matrix: np.ndarray) -> np.ndarray:
    """The float64 values a float32 file holds for `matrix`."""
    return np.asarray(matrix, np.float32).astype(np.float64)


def pack_sens(
    path: Path,
    count: int = 3,
    *,
    poses: dict[int, np.ndarray] | None = None,
    payloads: dict[int, bytes] | None = None,
    timestamps: list[int] | None = None,
    version: int = 4,
    name: bytes = b"StructureSensor",
    name_length: int | None = None,
    depth_type: int = 1,
    size: tuple[int, int] = (WIDTH, HEIGHT),
    depth_shift: float = 1000.0,
    intrinsics: np.ndarray = SCANNET_INTRINSICS,
    num_frames: int | None = None,
) -> Path:
    """A .sens v4 file encoded field by field as ScanNet's sensorData.h lays it out (independent of
    SensWriter): frame i holds raw_depth(i) (zlib, or raw for depth_type 0) and camera_pose(i), unless
    `poses` or `payloads` (the stored depth bytes) say otherwise; then the IMU count (0)."""
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = intrinsics
    matrix = lambda m: struct.pack("<16f", *np.asarray(m, np.float64).ravel())  # noqa: E731
    parts = [struct.pack("<I", version), struct.pack("<Q", len(name) if name_length is None else name_length), name,
             matrix(intrinsic), matrix(np.eye(4)), matrix(intrinsic), matrix(np.eye(4)),
             struct.pack("<iiIIIIfQ", 2, depth_type, *size, *size, depth_shift,
                         count if num_frames is None else num_frames)]
    for index in range(count):
        raw = raw_depth(index).astype("<u2").tobytes()
        depth = (payloads or {}).get(index, zlib.compress(raw) if depth_type == 1 else raw)
        colour = b"\xff\xd8 not really a jpeg"
        stamp = timestamps[index] if timestamps is not None else 0
        parts += [matrix((poses or {}).get(index, camera_pose(index))),
                  struct.pack("<QQQQ", stamp, stamp, len(colour), len(depth)), colour, depth]
    parts.append(struct.pack("<Q", 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"".join(parts))
    return path


# --- header and frames -------------------------------------------------------------------------


def test_frames_round_trip_as_the_scannet_export_of_the_same_frames_reads_them(tmp_path: Path) -> None:
    build_scannet(tmp_path / "export", numbers=(0, 1, 2, 3), lost=())
    exported = list(ScanNetReader(tmp_path / "export"))
    sens = tmp_path / "scene.sens"
    assert write_sens(sens, exported, SCANNET_INTRINSICS) == 4

    # The header and first frame, parsed by hand.
    data = sens.read_bytes()
    version, name_length = struct.unpack_from("<IQ", data, 0)
    offset = 12 + name_length
    intrinsic_depth = np.array(struct.unpack_from("<16f", data, offset + 128)).reshape(4, 4)
    color_type, depth_type, _, _, width, height, shift, frames = struct.unpack_from("<iiIIIIfQ", data, offset + 256)
    assert (version, depth_type, width, height, shift, frames) == (4, 1, WIDTH, HEIGHT, 1000.0, 4)
    assert color_type == 2 and data[12:offset] == b"scfusion-ti"
    np.testing.assert_array_equal(intrinsic_depth[:3, :3], SCANNET_INTRINSICS)
    first = offset + 256 + 36
    pose = np.array(struct.unpack_from("<16f", data, first)).reshape(4, 4)
    _, stamp, colour_size, depth_size = struct.unpack_from("<QQQQ", data, first + 64)
    depth_at = first + 96 + colour_size
    stored = np.frombuffer(zlib.decompress(data[depth_at : depth_at + depth_size]), "<u2").reshape(HEIGHT, WIDTH)
    np.testing.assert_array_equal(stored, raw_depth(0))
    np.testing.assert_array_equal(pose, f32(camera_pose(0)))
    assert stamp == 0 and data[depth_at : depth_at + 2] != b"\xff\xd8"  # colour (a JPEG) before depth
    assert data[first + 96 : first + 98] == b"\xff\xd8"

    reader = open_source(sens)
    assert isinstance(reader, SensReader) and reader.format_name == "sens" and reader.total_entries == 4
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 1, 2, 3] and reader.skipped.total == 0
    for frame, scannet in zip(frames, exported):
        np.testing.assert_array_equal(frame.depth, scannet.depth)  # bit for bit
        np.testing.assert_array_equal(frame.depth, raw_depth(frame.index).astype(np.float32) / np.float32(1000))
        np.testing.assert_array_equal(frame.pose, f32(scannet.pose))  # the float32 the file holds
        np.testing.assert_allclose(frame.pose, camera_pose(frame.index), atol=1e-6)
        np.testing.assert_array_equal(frame.intrinsics, SCANNET_INTRINSICS)
        assert frame.timestamp == pytest.approx(frame.index / 30.0, abs=1e-6) and frame.source == str(sens)
    assert reader.file_timestamps  # 0, 33333, 66667, 100000 us
    assert reader.image_size() == (WIDTH, HEIGHT) and reader.up_axis == "z" and reader.floor_height == 0.0
    assert (reader.depth_scale, reader.depth_scale_source) == (1000.0, "depth_shift of scene.sens")
    assert reader.intrinsics_source == "intrinsic_depth of scene.sens" and reader.pose_source == sens


def test_raw_ushort_depth_and_every_frames_selection(tmp_path: Path) -> None:
    sens = pack_sens(tmp_path / "raw.sens", count=5, depth_type=0, payloads={1: b"x" * 7, 3: b"y" * 7})
    reader = open_source(sens, ReaderOptions(every=2, frames=2))  # frames 1 and 3 are damaged: never read
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 2] and reader.skipped.total == 0
    for frame in frames:
        np.testing.assert_array_equal(frame.depth, raw_depth(frame.index) / np.float32(1000))
        np.testing.assert_array_equal(frame.pose, f32(camera_pose(frame.index)))


def test_lost_tracking_pose_is_skipped_and_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    sens = pack_sens(tmp_path / "lost.sens", count=4, poses={1: LOST})
    reader = open_source(sens)
    assert [frame.index for frame in reader] == [0, 2, 3]
    assert dict(reader.skipped.reasons) == {SkipReason.LOST_TRACKING: 1}
    assert warnings_of(caplog) == [f"skipping {sens}: pose is infinite (invalid tracking) (frame 1)"]
    # the writer keeps ScanNet's -inf marker too
    written = tmp_path / "written.sens"
    write_sens(written, [dataclasses.replace(frame, pose=LOST) if frame.index == 2 else frame
                         for frame in open_source(sens)], SCANNET_INTRINSICS)
    again = open_source(written)  # frames 0, 2 (lost), 3, numbered by their place in the file: 0, 1, 2
    assert [frame.index for frame in again] == [0, 2] and dict(again.skipped.reasons) == {SkipReason.LOST_TRACKING: 1}
    np.testing.assert_array_equal(list(again)[1].depth, raw_depth(3) / np.float32(1000))


def test_timestamps_in_microseconds_when_they_increase_else_the_nominal_rate(tmp_path: Path) -> None:
    stamps = [1_500_000, 1_533_366, 1_566_700]
    reader = open_source(pack_sens(tmp_path / "timed.sens", timestamps=stamps))
    assert [frame.timestamp for frame in reader] == [1.5, 1.533366, 1.5667] and reader.file_timestamps
    for name, bad in (("zero", [0, 0, 0]), ("backwards", [2_000_000, 1_000_000, 3_000_000])):
        reader = open_source(pack_sens(tmp_path / f"{name}.sens", timestamps=bad))
        assert [frame.timestamp for frame in reader] == [0.0, 1 / 30.0, 2 / 30.0] and not reader.file_timestamps


# --- damaged files -------------------------------------------------------------------------------


def frame_starts(count: int, name: bytes = b"StructureSensor") -> list[int]:
    """Where each frame of pack_sens(count=count) starts, and where the last one ends."""
    starts = [12 + len(name) + 256 + 36]  # version, name, four matrices, the format fields
    for index in range(count):
        depth = zlib.compress(raw_depth(index).astype("<u2").tobytes())
        starts.append(starts[-1] + 96 + len(b"\xff\xd8 not really a jpeg") + len(depth))
    return starts


def test_truncated_file_lists_the_complete_frames_and_warns_once(tmp_path: Path, caplog) -> None:
    full = pack_sens(tmp_path / "full.sens", count=4).read_bytes()
    starts = frame_starts(4)
    assert len(full) == starts[4] + 8  # then the IMU count
    cuts = ((starts[4], 4), (starts[4] - 5, 3), (starts[3] + 50, 3), (starts[3], 3), (starts[2] + 100, 2))
    for keep, listed in cuts:
        caplog.clear()
        cut = tmp_path / f"cut{keep}.sens"
        cut.write_bytes(full[:keep])
        reader = open_source(cut)
        assert reader.total_entries == listed
        assert [frame.index for frame in reader] == list(range(listed)) and reader.skipped.total == 0
        expected = [] if listed == 4 else [  # without the IMU count the frames are whole
            f"{cut}: truncated: the header lists 4 frames, the file ends after {listed} complete ones "
            f"({4 - listed} missing)"
        ]
        assert warnings_of(caplog) == expected


def test_frames_whose_depth_is_damaged_are_skipped_naming_the_file_and_frame(tmp_path: Path, caplog) -> None:
    good = zlib.compress(raw_depth(1).astype("<u2").tobytes())
    payloads = {
        1: good[:2] + bytes(len(good) - 2),  # the zlib header, then zeros
        2: zlib.compress(raw_depth(2, height=HEIGHT - 1).astype("<u2").tobytes()),  # one row short
        3: good[: len(good) // 2],  # stops half way
    }
    sens = pack_sens(tmp_path / "bad.sens", count=5, payloads=payloads)
    reader = open_source(sens)
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 4]
    np.testing.assert_array_equal(frames[1].depth, raw_depth(4) / np.float32(1000))
    assert dict(reader.skipped.reasons) == {SkipReason.UNREADABLE_DEPTH: 3}
    messages = warnings_of(caplog)
    assert len(messages) == 3 and all(message.startswith(f"skipping {sens}: frame ") for message in messages)
    assert messages[0].startswith(f"skipping {sens}: frame 1: the depth does not decompress (zlib: ")
    assert messages[1] == f"skipping {sens}: frame 2: the depth holds 352 bytes, expected 384 (16x12 uint16)"
    assert messages[2].startswith(f"skipping {sens}: frame 3: the depth does not decompress")


BAD_HEADERS = {
    # name: (pack_sens arguments, what the message says)
    "version 3": ({"version": 3}, ".sens version 3, expected 4"),
    "occi depth": ({"depth_type": 2}, "depth compression 'occi_ushort' is not supported"),
    "unknown depth": ({"depth_type": 7}, "depth compression 'unknown type 7' is not supported"),
    "zero width": ({"size": (0, HEIGHT)}, "damaged .sens header (depth images of 0x12 pixels)"),
    "huge height": ({"size": (WIDTH, 70000)}, "damaged .sens header (depth images of 16x70000 pixels)"),
    "huge name": ({"name_length": 1 << 40}, "damaged .sens header (a sensor name of"),
    "frame count": ({"num_frames": 1 << 60}, "damaged .sens header (1152921504606846976 frames)"),
    "no frames": ({"count": 0}, "the header lists no frames"),
    "zero depth_shift": ({"depth_shift": 0.0}, "depth_shift (0) is not a number of raw units per metre"),
    "zero focal": ({"intrinsics": np.diag([0.0, 21.0, 1.0])}, "unusable intrinsic_depth (focal lengths"),
}


@pytest.mark.parametrize("case", list(BAD_HEADERS))
def test_a_bad_header_is_one_line_naming_the_file(tmp_path: Path, case: str) -> None:
    arguments, says = BAD_HEADERS[case]
    sens = pack_sens(tmp_path / "bad.sens", **arguments)
    with pytest.raises(UserError) as caught:
        open_source(sens)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{sens}: ") and says in message, message


def test_a_header_cut_short_and_a_file_without_a_whole_frame_are_refused(tmp_path: Path) -> None:
    full = pack_sens(tmp_path / "full.sens", count=2).read_bytes()
    header_end = frame_starts(0)[0]
    for keep, says in ((8, "not a ScanNet .sens file (only 8 bytes)"), (100, "truncated .sens header (100 bytes)"),
                       (header_end + 50, "truncated: the header lists 2 frames, the file holds none complete")):
        cut = tmp_path / f"cut{keep}.sens"
        cut.write_bytes(full[:keep])
        with pytest.raises(UserError, match="^" + str(cut) + ": ") as caught:
            open_source(cut)
        assert says in str(caught.value)


def test_options_override_the_files_depth_shift_and_intrinsics(tmp_path: Path) -> None:
    sens = pack_sens(tmp_path / "tum_like.sens", depth_shift=5000.0)
    reader = open_source(sens)
    assert (reader.depth_scale, reader.depth_scale_source) == (5000.0, "depth_shift of tum_like.sens")
    np.testing.assert_array_equal(next(iter(reader)).depth, raw_depth(0) / np.float32(5000))
    reader = open_source(sens, ReaderOptions(depth_scale=500.0))
    assert (reader.depth_scale, reader.depth_scale_source) == (500.0, "--depth-scale")
    np.testing.assert_array_equal(next(iter(reader)).depth, raw_depth(0) / np.float32(500))
    # A header without a usable depth_shift or intrinsics still opens when the options give them.
    broken = pack_sens(tmp_path / "broken.sens", depth_shift=float("nan"), intrinsics=np.zeros((3, 3)))
    reader = open_source(broken, ReaderOptions(depth_scale=1000.0, intrinsics=(20.0, 21.0, 7.5, 5.5)))
    frame = next(iter(reader))
    np.testing.assert_array_equal(frame.depth, raw_depth(0) / np.float32(1000))
    np.testing.assert_array_equal(frame.intrinsics, SCANNET_INTRINSICS)
    assert reader.intrinsics_source == "--intrinsics"


# --- sources and detection -----------------------------------------------------------------------


def test_a_scan_folder_holding_one_sens_reads_it(tmp_path: Path) -> None:
    scan = tmp_path / "scene0000_00"
    sens = pack_sens(scan / "scene0000_00.sens", count=3)
    (scan / "scene0000_00_vh_clean.ply").write_bytes(b"ply\n")  # what a ScanNet scan folder also holds
    (scan / "scene0000_00.txt").write_text("axisAlignment = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n")
    assert detect_format(scan, ReaderOptions()) == "sens" and detect_format(sens, ReaderOptions()) == "sens"
    reader = open_source(scan)
    assert isinstance(reader, SensReader) and reader.sens_path == sens and reader.root == scan
    for frame in reader:
        np.testing.assert_array_equal(frame.depth, raw_depth(frame.index) / np.float32(1000))


def test_a_folder_with_several_sens_files_is_refused_naming_them(tmp_path: Path) -> None:
    pack_sens(tmp_path / "b.sens")
    pack_sens(tmp_path / "a.sens")
    with pytest.raises(UserError) as caught:
        open_source(tmp_path)
    assert str(caught.value) == f"{tmp_path}: several .sens files (a.sens, b.sens): pass the one to read"
    assert len(open_source(tmp_path / "b.sens")) == 3


def test_detection_of_the_other_formats_is_unchanged(tmp_path: Path) -> None:
    export = tmp_path / "scan"
    build_scannet(export, numbers=(0, 1), lost=())
    pack_sens(export / "scan.sens")  # a scan folder exported in place: the export is what is read
    assert detect_format(export, ReaderOptions()) == "scannet"
    assert isinstance(open_source(export), ScanNetReader)
    missing = tmp_path / "absent.sens"
    with pytest.raises(UserError, match=f"^{missing}: file not found$"):
        open_source(missing)
    with pytest.raises(UserError, match=f"^{tmp_path / 'absent'}: folder not found$"):
        open_source(tmp_path / "absent")
    text = tmp_path / "notes.txt"
    text.write_text("x")
    with pytest.raises(UserError, match=f"^{text}: not a folder \\(a sequence is a folder, a ScanNet .sens file"):
        open_source(text)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="unknown sequence layout .* or a folder holding a .sens\\)$"):
        open_source(tmp_path / "empty")


def test_frames_read_on_several_threads_at_once(tmp_path: Path) -> None:
    reader = open_source(pack_sens(tmp_path / "threads.sens", count=6))
    results: dict[int, list[np.ndarray]] = {}

    def read_all(worker: int) -> None:
        results[worker] = [reader._read_raw_depth(entry) for entry in reversed(reader.entries) for _ in range(5)]

    threads = [threading.Thread(target=read_all, args=(worker,)) for worker in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for depths in results.values():
        expected = [raw_depth(index) for index in reversed(range(6)) for _ in range(5)]
        assert len(depths) == 30 and all(np.array_equal(a, b) for a, b in zip(depths, expected))


def test_the_writer_refuses_a_frame_of_another_size(tmp_path: Path) -> None:
    frame = next(iter(open_source(pack_sens(tmp_path / "one.sens", count=1))))
    with SensWriter(tmp_path / "out.sens", SCANNET_INTRINSICS, WIDTH + 1, HEIGHT, color=False) as writer:
        with pytest.raises(ValueError, match="frame 0 is 16x12, the file's depth is 17x12"):
            writer.write(frame)
    with pytest.raises(ValueError, match="no frames"):
        write_sens(tmp_path / "none.sens", [], SCANNET_INTRINSICS)


def test_inspect_a_sens_file(tmp_path: Path) -> None:
    sens = pack_sens(tmp_path / "scene.sens", count=4, poses={2: LOST})
    result = CliRunner().invoke(app, ["inspect", str(sens)], env=WIDE)
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert _table_row(out, "format") == "sens (detected)"
    assert _table_row(out, "frames") == "4 listed, 4 selected, 3 usable, 1 skipped"
    assert _table_row(out, "skipped") == "1 lost tracking (-inf pose)"
    assert _table_row(out, "intrinsics") == "fx 20  fy 21  cx 7.5  cy 5.5  (intrinsic_depth of scene.sens)"
    assert _table_row(out, "depth scale") == "1000 units per metre (depth_shift of scene.sens)"
    assert _table_row(out, "image size") == "16 x 12" and _table_row(out, "poses") == str(sens)
    assert _table_row(out, "floor height") == "0 m (map frame)"


# --- the target ------------------------------------------------------------------------


def run_mapping_in_process(source: Path, out: Path) -> None:
    result = CliRunner().invoke(app, ["run", str(source), "--no-completion", "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output


@pytest.mark.slow
def test_the_room_as_a_scannet_export_and_as_a_sens_file_maps_bit_for_bit(taichi_cpu, tmp_path: Path) -> None:
    export = write_room_sequence(tmp_path / "export")
    # ScanNetWriter's text keeps 9 decimals of a pose and 6 of the intrinsics, which float32 cannot
    # hold exactly: both containers are given the float32 values, the export as exact text.
    frames = [dataclasses.replace(frame, pose=f32(frame.pose)) for frame in ScanNetReader(export)]
    intrinsics = f32(K)
    for frame in frames:
        np.savetxt(export / "pose" / f"{frame.index}.txt", frame.pose, fmt="%.17g")
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = intrinsics
    np.savetxt(export / "intrinsic" / "intrinsic_depth.txt", intrinsic, fmt="%.17g")
    sens = tmp_path / "scene_room" / "scene_room.sens"  # in a scan folder, as ScanNet ships it
    assert write_sens(sens, frames, intrinsics) == len(frames) == 10

    from_export, from_sens = list(open_source(export)), list(open_source(sens.parent))
    assert len(from_export) == len(from_sens) == 10
    for a, b in zip(from_export, from_sens):
        assert a.index == b.index
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.intrinsics, b.intrinsics)

    run_mapping_in_process(export, tmp_path / "run_export")
    run_mapping_in_process(sens, tmp_path / "run_sens")
    for name in ("map.npz", "map_state.npz"):
        with np.load(tmp_path / "run_export" / name) as expected, np.load(tmp_path / "run_sens" / name) as got:
            assert sorted(expected.files) == sorted(got.files) and len(expected.files) > 5
            for key in expected.files:
                np.testing.assert_array_equal(got[key], expected[key], err_msg=f"{name}: {key}")
    with np.load(tmp_path / "run_sens" / "map.npz") as arrays:
        assert (arrays["state"] == 2).sum() > 100  # the room's walls, not an empty map
