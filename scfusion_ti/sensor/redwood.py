"""Redwood (DESIGN.md section 7): `depth/NNNNN.png` uint16 mm and a `.log` trajectory whose records
are a line "id id next_id" then a 4x4 camera-to-world matrix, one record per depth image in order
(as Open3D reads it). The format has no intrinsics file: the PrimeSense default, or --intrinsics."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.sensor.base import Entry, ReaderOptions, SequenceReader, numbered_files
from scfusion_ti.sensor.pose_text import parse_matrix_rows

log = logging.getLogger("scfusion")

PRIMESENSE_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # fx, fy, cx, cy
DEFAULT_LOG = "trajectory.log"


@dataclass(frozen=True)
class LogRecord:
    pose: np.ndarray | None
    problem: str | None  # why the record's matrix does not parse
    line: int  # of the record's header, 1-based


def _is_header(fields: list[str]) -> bool:
    return len(fields) == 3 and all(field.lstrip("-").isdigit() for field in fields)


def read_log(path: Path) -> list[LogRecord]:
    """The records of a Redwood .log, in file order. A record is found by its 3-integer header, so one
    damaged record (a missing or wordy row) spoils only itself, not every record after it."""
    records: list[LogRecord] = []
    header_line: int | None = None
    rows: list[str] = []

    def close_record() -> None:
        if header_line is None:
            return
        try:
            records.append(LogRecord(parse_matrix_rows(rows), None, header_line))
        except ValueError as error:
            records.append(LogRecord(None, f"unreadable pose: {error}", header_line))

    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if _is_header(fields):
            close_record()
            header_line, rows = number, []
        elif header_line is not None:
            rows.append(line)
    close_record()
    return records


def choose_log(root: Path, explicit: Path | None) -> Path:
    """--trajectory if given (as is, else inside the folder), else trajectory.log, else the only .log."""
    if explicit is not None:
        for candidate in (explicit, root / explicit):
            if candidate.is_file():
                return candidate
        raise UserError(f"{explicit}: trajectory file not found")
    if (root / DEFAULT_LOG).is_file():
        return root / DEFAULT_LOG
    logs = sorted(root.glob("*.log"))
    if len(logs) == 1:
        return logs[0]
    if not logs:
        raise UserError(f"{root}: no .log trajectory found (pass --trajectory FILE)")
    names = ", ".join(path.name for path in logs)
    raise UserError(f"{root}: several .log files ({names}) and no {DEFAULT_LOG}: pass --trajectory FILE")


class RedwoodReader(SequenceReader):
    format_name = "redwood"
    default_up = "auto"
    depth_scale = 1000.0

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        has_log = options.trajectory is not None or any(root.glob("*.log"))
        return (root / "depth").is_dir() and has_log

    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        return (
            intrinsics_matrix(*PRIMESENSE_INTRINSICS),
            "PrimeSense default: Redwood has no intrinsics file; --intrinsics overrides",
        )

    def _list_entries(self) -> list[Entry]:
        self.pose_source = choose_log(self.root, self.options.trajectory)
        records = read_log(self.pose_source)
        if not records:
            raise UserError(f"{self.pose_source}: no pose records (expected 'id id next_id' then 4 rows)")
        depth_files = numbered_files(self.root / "depth", ".png")
        if len(records) > len(depth_files):
            log.info(
                "%s: %d records for %d depth images; the extra records are ignored",
                self.pose_source, len(records), len(depth_files),
            )
        entries = []
        for position, (number, depth_path) in enumerate(depth_files):
            entry = Entry(index=number, timestamp=number / self.nominal_rate_hz, depth_path=depth_path)
            if position < len(records):
                record = records[position]
                entry.pose, entry.bad_pose = record.pose, record.problem
                entry.pose_origin = f"{self.pose_source.name} record {position} at line {record.line}"
            else:
                entry.missing_pose = f"{self.pose_source.name} has only {len(records)} records"
            entries.append(entry)
        return entries
