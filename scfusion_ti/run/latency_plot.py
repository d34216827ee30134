"""latency.png: the front-end time of every frame over the run's wall time, against the sensor's
frame budget, with the completion events (sub-maps fused, CRF results written back, failures) and
the due queue's length below. Past 10,000 frames the trace is thinned (backend/stats.py): each point
is the slowest of consecutive frames, so spikes stay; the p95 line is the run's (timings.json)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scfusion_ti.backend.stats import LatencyTrace

LATENCY_FILE = "latency.png"
_EVENT_STYLE = {"fused": ("tab:green", "sub-map fused"), "crf": ("tab:purple", "CRF written back"),
                "failed": ("tab:red", "worker error")}


def write_latency_plot(folder: Path, trace: LatencyTrace, rate_hz: float, mapping_only: bool,
                       p95_ms: float | None = None) -> list[str]:
    """latency.png (nothing if no frame was integrated). p95_ms: the front-end p95 to draw (the
    run's, timings.json's per_frame; default: the trace's, which a long run keeps thinned)."""
    if not trace.frame_seconds:
        return []
    # matplotlib: slow to import, and its Agg backend is chosen only when a plot is drawn.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seconds = np.asarray(trace.frame_seconds)
    milliseconds = np.asarray(trace.front_end_ms)
    gaps = _gaps(seconds)
    panels = 1 if mapping_only else 2
    figure, axes = plt.subplots(panels, 1, figsize=(10, 3.2 * panels + 0.6), sharex=True, squeeze=False)
    top = axes[0, 0]
    top.plot(np.insert(seconds, gaps, np.nan), np.insert(milliseconds, gaps, np.nan), lw=0.7, marker=".", ms=2,
             color="tab:blue", label="front-end ms per frame")
    if rate_hz > 0:
        top.axhline(1000.0 / rate_hz, color="tab:orange", ls="--", lw=1, label=f"frame budget at {rate_hz:g} Hz")
    p95 = float(np.percentile(milliseconds, 95)) if p95_ms is None else float(p95_ms)
    top.axhline(p95, color="grey", ls=":", lw=1, label=f"p95 {p95:.1f} ms")
    top.set_ylabel("ms")
    top.set_ylim(0, max(p95 * 2.0, 1000.0 / rate_hz * 1.3 if rate_hz > 0 else 0, 1.0))
    top.set_title("front-end latency per frame" + ("" if mapping_only else " and completion events"), fontsize=10)
    if not mapping_only:
        _draw_events(top, trace)
        bottom = axes[1, 0]
        bottom.step(seconds, trace.queue_length, where="post", color="tab:brown", lw=1, label="due boxes waiting")
        lags = [(event.seconds, event.lag_frames) for event in trace.events if event.kind == "fused"]
        if lags:
            twin = bottom.twinx()
            twin.plot(*zip(*lags), "o", ms=3, color="tab:green", label="lag of each fused sub-map (frames)")
            twin.set_ylabel("lag, frames")
            twin.legend(loc="upper right", fontsize=8)
        bottom.set_ylabel("queue length")
        bottom.legend(loc="upper left", fontsize=8)
    top.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("seconds since the first frame")
    figure.tight_layout()
    figure.savefig(folder / LATENCY_FILE, dpi=100)
    plt.close(figure)
    return [LATENCY_FILE]


def _gaps(seconds: np.ndarray) -> np.ndarray:
    """Where the line breaks: before frames that came much later than usual (e.g. after a
    synchronous completion), so the plot does not draw a ramp across the wait."""
    if len(seconds) < 3:
        return np.zeros(0, np.int64)
    steps = np.diff(seconds)
    return np.flatnonzero(steps > 5 * np.median(steps) + 0.05) + 1


def _draw_events(axis, trace: LatencyTrace) -> None:
    for kind, (colour, label) in _EVENT_STYLE.items():
        times = [event.seconds for event in trace.events if event.kind == kind]
        if times:  # a long run's trace keeps every event_stride-th event; the legend counts them all
            count = max(len(times), trace.event_counts.get(kind, 0))
            axis.vlines(times, 0, 1, transform=axis.get_xaxis_transform(), colors=colour, lw=0.6, alpha=0.6,
                        label=f"{label} ({count})")
