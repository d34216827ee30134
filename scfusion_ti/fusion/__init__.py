"""Sub-map fusion (DESIGN.md section 5): a completed box into the map by the state-gated rules or
the naive baseline, and the CRF's snapshot and write-back. Called by the map owner only."""

from scfusion_ti.fusion.crf_write_back import CRFSnapshot, WriteBackCounts, read_crf_snapshot, write_back_crf
from scfusion_ti.fusion.submap_fusion import FusionCounts, fuse_submap

__all__ = ["CRFSnapshot", "FusionCounts", "WriteBackCounts", "fuse_submap", "read_crf_snapshot", "write_back_crf"]
