"""Bad input: what makes a run impossible is one UserError naming the path; a bad frame is skipped,
warned about once (naming its file) and counted, and the frames around it still read."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.depth_png import png_problem
from scfusion_ti.sensor.registry import open_source
from scfusion_ti.sensor.skips import SkipReason
from sequence_builders import build_redwood, build_scannet, build_tum, camera_pose, raw_depth, write_matrix, write_png
from sim_sensor.source import register as register_sim_source

register_sim_source()  # the `sim:SEED` scheme, as runners/__init__.py does for the CLI


def warnings_of(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The warnings, less the one about intrinsics made for another image size: the builders' 16x12
    images meet TUM's and Redwood's 640x480 defaults (tests/test_readers.py checks that warning)."""
    return [record.getMessage() for record in caplog.records
            if record.levelname == "WARNING" and "principal point" not in record.getMessage()]


# --- fatal -----------------------------------------------------------------------------------


def _scannet_without_intrinsics(root: Path) -> None:
    build_scannet(root)
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()


def _scannet_without_depth(root: Path) -> None:
    build_scannet(root, numbers=(), lost=())


def _scannet_with_text_intrinsics(root: Path) -> None:
    build_scannet(root)
    (root / "intrinsic" / "intrinsic_depth.txt").write_text("fx fy\ncx cy\n")


def _scannet_with_zero_focal(root: Path) -> None:
    build_scannet(root)
    write_matrix(root / "intrinsic" / "intrinsic_depth.txt", np.diag([0.0, 0.0, 1.0, 1.0]))


def _tum_unknown_camera(root: Path) -> None:
    build_tum(root, [1.0], [1.0])


def _redwood_two_logs(root: Path) -> None:
    build_redwood(root, log_names=("a.log", "b.log"))


def _redwood_empty_log(root: Path) -> None:
    build_redwood(root, log_names=())
    (root / "trajectory.log").write_text("no records here\n")


INTRINSICS_FILE = "{root}/intrinsic/intrinsic_depth.txt: "
FATAL_CASES: dict[str, tuple[Callable[[Path], object], ReaderOptions, str, str]] = {
    # name: (make the folder, options, how the message starts, what it says)
    "missing folder": (lambda root: None, ReaderOptions(), "{root}: ", "folder not found"),
    "no depth images": (_scannet_without_depth, ReaderOptions(), "{root}: ", "no depth frames found"),
    "unknown layout": (lambda root: root.mkdir(), ReaderOptions(), "{root}: ", "unknown sequence layout"),
    "no intrinsics": (_scannet_without_intrinsics, ReaderOptions(), INTRINSICS_FILE, "not found"),
    "text intrinsics": (_scannet_with_text_intrinsics, ReaderOptions(), INTRINSICS_FILE, "unreadable"),
    "zero focal": (_scannet_with_zero_focal, ReaderOptions(), INTRINSICS_FILE, "focal lengths"),
    "tum camera unknown": (_tum_unknown_camera, ReaderOptions(), "{root}: ", "pass --intrinsics fx,fy,cx,cy"),
    "tum no groundtruth": (
        lambda root: (build_tum(root, [1.0], [1.0]), (root / "groundtruth.txt").unlink()),
        ReaderOptions(intrinsics=(500, 500, 8, 6)),
        "{root}/groundtruth.txt: ",
        "not found",
    ),
    "several logs": (_redwood_two_logs, ReaderOptions(), "{root}: ", "several .log files (a.log, b.log)"),
    "missing --trajectory": (build_redwood, ReaderOptions(trajectory=Path("nope.log")), "nope.log: ", "not found"),
    "log without records": (_redwood_empty_log, ReaderOptions(), "{root}/trajectory.log: ", "no pose records"),
}


@pytest.mark.parametrize("case", list(FATAL_CASES))
def test_fatal_input_is_one_line_naming_the_path(tmp_path: Path, case: str) -> None:
    make, options, starts, says = FATAL_CASES[case]
    root = tmp_path / "sequence"
    make(root)
    with pytest.raises(UserError) as caught:
        open_source(root, options)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(starts.format(root=root)), message
    assert says in message, message


def test_several_logs_error_says_to_pass_trajectory(tmp_path: Path) -> None:
    _redwood_two_logs(tmp_path)
    with pytest.raises(UserError, match="pass --trajectory FILE"):
        open_source(tmp_path)
    assert len(open_source(tmp_path, ReaderOptions(trajectory=Path("b.log")))) == 3


def test_a_file_is_not_a_sequence(tmp_path: Path) -> None:
    path = write_png(tmp_path / "one.png", raw_depth(0))
    with pytest.raises(UserError, match=f"^{path}: not a folder"):
        open_source(path)


def test_no_usable_frame_is_fatal_after_reading(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    build_scannet(tmp_path, numbers=(), lost=(0, 1, 2))
    reader = open_source(tmp_path)
    with pytest.raises(UserError) as caught:
        list(reader)
    assert str(caught.value) == f"{tmp_path}: no usable frame among 3 selected (3 lost tracking (-inf pose))"
    assert len(warnings_of(caplog)) == 3


def test_auto_up_without_any_valid_pose_is_fatal(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=(), lost=(0,))
    with pytest.raises(UserError, match="no valid pose to choose the up axis"):
        _ = open_source(tmp_path, ReaderOptions(up="auto")).up_axis


@pytest.mark.parametrize(
    ("options", "says"),
    [
        (dict(up="w"), "--up: unknown axis 'w'"),
        (dict(every=0), "--every must be at least 1"),
        (dict(frames=0), "--frames must be at least 1"),
        (dict(intrinsics=(-5.0, 5.0, 1.0, 1.0)), "--intrinsics: focal lengths must be positive"),
        (dict(intrinsics=(5.0, 5.0, 1.0)), "--intrinsics: expected fx,fy,cx,cy"),
    ],
)
def test_bad_options(options: dict, says: str) -> None:
    with pytest.raises(UserError, match=f"^{says}".replace("(", r"\(")):
        ReaderOptions(**options)


def test_malformed_sim_source() -> None:
    with pytest.raises(UserError, match="^sim:abc: expected sim:SEED"):
        open_source("sim:abc")


# --- per frame -------------------------------------------------------------------------------


def _truncate_half(root: Path) -> Path:
    path = root / "depth" / "2.png"
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    return path


def _cut_iend(root: Path) -> Path:
    path = root / "depth" / "2.png"
    path.write_bytes(path.read_bytes()[:-12])
    return path


def _corrupt_middle(root: Path) -> Path:
    path = root / "depth" / "2.png"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


def _not_a_png(root: Path) -> Path:
    path = root / "depth" / "2.png"
    path.write_text("this is not an image")
    return path


def _wrong_size(root: Path) -> Path:
    return write_png(root / "depth" / "2.png", raw_depth(2, width=8, height=6))


def _eight_bit(root: Path) -> Path:
    return write_png(root / "depth" / "2.png", (raw_depth(2) // 16).astype(np.uint8))


def _three_channels(root: Path) -> Path:
    return write_png(root / "depth" / "2.png", np.dstack([raw_depth(2)] * 3))


def _nan_pose(root: Path) -> Path:
    pose = camera_pose(2)
    pose[1, 3] = np.nan
    return write_matrix(root / "pose" / "2.txt", pose)


def _text_pose(root: Path) -> Path:
    path = root / "pose" / "2.txt"
    path.write_text("1 0 0 0\n0 one 0 0\n0 0 1 0\n0 0 0 1\n")
    return path


def _short_pose(root: Path) -> Path:
    path = root / "pose" / "2.txt"
    path.write_text("1 0 0 0\n0 1 0 0\n")
    return path


def _scaled_pose(root: Path) -> Path:
    pose = camera_pose(2)
    pose[:3, :3] *= 2.0
    return write_matrix(root / "pose" / "2.txt", pose)


def _mirrored_pose(root: Path) -> Path:
    pose = camera_pose(2)
    pose[:3, 0] *= -1.0  # orthonormal but left-handed
    return write_matrix(root / "pose" / "2.txt", pose)


def _missing_pose(root: Path) -> Path:
    (root / "pose" / "2.txt").unlink()
    return root / "depth" / "2.png"


FRAME_CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    "truncated png": (_truncate_half, SkipReason.UNREADABLE_DEPTH),
    "png without IEND": (_cut_iend, SkipReason.UNREADABLE_DEPTH),
    "corrupt png": (_corrupt_middle, SkipReason.UNREADABLE_DEPTH),
    "not a png": (_not_a_png, SkipReason.UNREADABLE_DEPTH),
    "wrong size": (_wrong_size, SkipReason.WRONG_DEPTH_SIZE),
    "uint8 depth": (_eight_bit, SkipReason.BAD_DEPTH_FORMAT),
    "three channels": (_three_channels, SkipReason.BAD_DEPTH_FORMAT),
    "nan pose": (_nan_pose, SkipReason.BAD_POSE),
    "text pose": (_text_pose, SkipReason.BAD_POSE),
    "short pose": (_short_pose, SkipReason.BAD_POSE),
    "scaled pose": (_scaled_pose, SkipReason.BAD_POSE),
    "mirrored pose": (_mirrored_pose, SkipReason.BAD_POSE),
    "depth without a pose": (_missing_pose, SkipReason.NO_POSE),
}


@pytest.mark.parametrize("case", list(FRAME_CASES))
def test_bad_frame_is_skipped_warned_and_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture, case: str) -> None:
    damage, reason = FRAME_CASES[case]
    build_scannet(tmp_path, numbers=(0, 1, 2, 3), lost=())
    damaged = damage(tmp_path)
    reader = open_source(tmp_path)
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 1, 3]
    assert dict(reader.skipped.reasons) == {reason: 1}
    warnings = warnings_of(caplog)
    assert len(warnings) == 1 and warnings[0].startswith(f"skipping {damaged}: "), warnings
    np.testing.assert_allclose(frames[2].depth, raw_depth(3) / 1000.0, rtol=1e-6)  # the next frame is intact


def test_png_check_refuses_every_truncation(tmp_path: Path) -> None:
    data = write_png(tmp_path / "d.png", raw_depth(0)).read_bytes()
    assert png_problem(data) is None
    assert all(png_problem(data[:cut]) is not None for cut in range(len(data)))
    # and what the check lets through decodes to the image that was written
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, raw_depth(0))


def test_tum_bad_groundtruth_lines_skip_only_their_frames(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    build_tum(root, [1.0, 2.0, 3.0, 4.0], [1.0, 4.0], extra_lines=("2.0 0 0 0 0 0 0 nan", "3.0 0 0 zero 0 0 0 1"))
    reader = open_source(root)
    assert [frame.timestamp for frame in reader] == [1.0, 4.0]
    assert dict(reader.skipped.reasons) == {SkipReason.BAD_POSE: 2}
    warnings = warnings_of(caplog)
    assert len(warnings) == 2
    assert "2.000000.png" in warnings[0] and "NaN" in warnings[0] and "groundtruth.txt line" in warnings[0]
    assert "3.000000.png" in warnings[1] and "not a number" in warnings[1]


def test_redwood_bad_record_skips_only_its_frame(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    build_redwood(tmp_path, count=3)
    log = tmp_path / "trajectory.log"
    lines = log.read_text().splitlines()
    lines[6] = "0 0 x 0"  # record 1, first matrix row
    log.write_text("\n".join(lines) + "\n")
    reader = open_source(tmp_path)
    assert [frame.index for frame in reader] == [0, 2]
    assert dict(reader.skipped.reasons) == {SkipReason.BAD_POSE: 1}
    (warning,) = warnings_of(caplog)
    assert warning.startswith(f"skipping {tmp_path / 'depth' / '00001.png'}: ") and "trajectory.log record 1" in warning


def test_redwood_depth_beyond_the_log_has_no_pose(tmp_path: Path) -> None:
    build_redwood(tmp_path, count=3)
    write_png(tmp_path / "depth" / "00003.png", raw_depth(3))
    reader = open_source(tmp_path)
    assert [frame.index for frame in reader] == [0, 1, 2]
    assert dict(reader.skipped.reasons) == {SkipReason.NO_POSE: 1}


def test_all_zero_depth_frame_is_legal(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=(0, 1), lost=())
    write_png(tmp_path / "depth" / "1.png", np.zeros_like(raw_depth(1)))
    frames = list(open_source(tmp_path))
    assert [frame.index for frame in frames] == [0, 1] and not frames[1].depth.any()


def test_odd_sized_first_frame_is_the_one_skipped(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=(0, 1, 2, 3), lost=())
    write_png(tmp_path / "depth" / "0.png", raw_depth(0, width=8, height=6))
    reader = open_source(tmp_path)
    assert [frame.index for frame in reader] == [1, 2, 3]
    assert dict(reader.skipped.reasons) == {SkipReason.WRONG_DEPTH_SIZE: 1} and reader.image_size() == (16, 12)
