"""What crosses the queues between the map owner and the completion worker: numpy arrays and plain
values only, never a Taichi object."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scfusion_ti.crf import CRFResult
from scfusion_ti.fusion import CRFSnapshot
from scfusion_ti.stages import COMPLETION, CRF


@dataclass(frozen=True)
class Ticket:
    """One due box on its way through extract, complete, fuse, CRF."""

    number: int  # 0, 1, 2, ... in order of extraction
    anchor: tuple[int, int, int]  # min-corner voxel index
    queued_frame: int  # map frame_count when the box entered the due queue
    extracted_frame: int  # map frame_count at extraction: the completion stamp its fusion writes


@dataclass(frozen=True)
class NetworkJob:
    ticket: Ticket
    network_input: np.ndarray  # float32 (2, S, S, S); the owner does not refill it before NetworkDone


@dataclass(frozen=True)
class CRFJob:
    ticket: Ticket
    snapshot: CRFSnapshot


@dataclass(frozen=True)
class NetworkDone:
    ticket: Ticket
    labels: np.ndarray  # uint8 (S, S, S), checked by the worker
    confidence: np.ndarray  # float32 (S, S, S) in [0, 1]
    milliseconds: float


@dataclass(frozen=True)
class CRFDone:
    ticket: Ticket
    snapshot: CRFSnapshot
    result: CRFResult
    milliseconds: float


@dataclass(frozen=True)
class JobFailed:
    ticket: Ticket
    stage: str  # "completion" or "crf"
    message: str  # one line: the exception's type and text


Job = NetworkJob | CRFJob
Outcome = NetworkDone | CRFDone | JobFailed


def job_stage(job: Job) -> str:
    """The stage a job's failure is counted under (JobFailed.stage)."""
    return COMPLETION if isinstance(job, NetworkJob) else CRF
