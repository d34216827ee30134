"""The training curve: losses and validation mean IoU against the step, from the CSV log."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)


def _column(rows: list[dict[str, str]], key: str) -> tuple[list[int], list[float]]:
    steps, values = [], []
    for row in rows:
        text = row.get(key, "")
        if text not in ("", "nan"):
            steps.append(int(row["step"]))
            values.append(float(text))
    return steps, values


def plot_training_curve(csv_path: Path | str, png_path: Path | str, title: str = "") -> None:
    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    figure, loss_axis = plt.subplots(figsize=(8, 4.5), dpi=100)
    for key, style in (("nll", "-"), ("gan_generator", ":"), ("gan_discriminator", "--")):
        steps, values = _column(rows, key)
        if steps and not all(math.isnan(v) for v in values):
            loss_axis.plot(steps, values, style, linewidth=1, label=key)
    loss_axis.set_xlabel("optimiser step")
    loss_axis.set_ylabel("loss")
    loss_axis.set_yscale("log")
    iou_axis = loss_axis.twinx()
    steps, values = _column(rows, "val_miou")
    if steps:
        iou_axis.plot(steps, values, "o-", color="tab:red", markersize=3, label="val mean IoU")
    iou_axis.set_ylabel("validation mean IoU")
    iou_axis.set_ylim(0, 1)
    handles = loss_axis.get_legend_handles_labels()[0] + iou_axis.get_legend_handles_labels()[0]
    if handles:
        loss_axis.legend(handles=handles, loc="center right", fontsize=8)
    loss_axis.set_title(title, fontsize=9)
    figure.tight_layout()
    figure.savefig(png_path)
    plt.close(figure)
