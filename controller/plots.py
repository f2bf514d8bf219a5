"""Figures of the reproduced experiments, drawn like the paper's Figs. 5–8 (PNG, matplotlib Agg).

Every function takes finished runs (``controller.experiments.CaseRun``) and a file path, draws
with the object-oriented API on its own ``Figure`` (no pyplot state, so it is safe in any
process and thread) and returns the path written. Positions are in the sagittal plane seen
from +X (Y to the right, Z up, mm), as in the paper's panels A.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Final

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from controller.experiments import (
    ABSOLUTE_THRESHOLD_MM,
    CONVERGENCE_AFTER_S,
    RELATIVE_THRESHOLD,
    CaseRun,
    speed_map,
    tangential_speeds,
    trajectory_metrics,
)
from controller.fpvc import tangential_speed

__all__ = [
    "plot_feedforward_comparison",
    "plot_force_velocity",
    "plot_speed_map",
    "plot_trajectory",
]

logger = logging.getLogger(__name__)

DPI: Final = 120
_COLOURS: Final = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _save(figure: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(path, dpi=DPI)
    logger.info("wrote %s", path)
    return path


def _label(run: CaseRun) -> str:
    suffix = " + feed-forward" if run.config.params.feedforward else ""
    return f"{run.case.description or run.case.name}{suffix}"


def _draw_reference(ax: Axes, run: CaseRun) -> None:
    trajectory = run.trajectory
    if trajectory.kind == "circle":
        points = np.array([*trajectory.sample(360), trajectory.point_at(0.0)])
    else:
        points = np.array(trajectory.sample(2))
    ax.plot(points[:, 1], points[:, 2], "k--", linewidth=1.2, label="reference")


def plot_trajectory(runs: Sequence[CaseRun], path: Path, title: str) -> Path:
    """Figs. 5–6: (A) reference vs actual path in the sagittal plane, (B) error over time.

    The error panel marks the convergence threshold of each case's criterion (±5 mm for the
    circle, ±10 % of the initial error for the line), our time to it (dot) and the paper's
    time (dashed line in the same colour).
    """
    figure = Figure(figsize=(12.0, 5.0), layout="constrained")
    ax_path, ax_error = figure.subplots(1, 2)
    if runs:
        _draw_reference(ax_path, runs[0])
    for colour, run in zip(_COLOURS, runs, strict=False):
        pedal = run.pedal_mm
        label = _label(run)
        ax_path.plot(pedal[:, 1], pedal[:, 2], color=colour, linewidth=1.0, label=label)
        ax_path.plot(pedal[0, 1], pedal[0, 2], "o", color=colour)
        metrics = trajectory_metrics(run)
        ax_error.plot(run.t_s, run.error_mm, color=colour, linewidth=1.0, label=label)
        criterion = run.case.criterion
        if criterion is not None:
            threshold = (
                ABSOLUTE_THRESHOLD_MM
                if criterion == "5mm"
                else RELATIVE_THRESHOLD * abs(metrics.initial_error_mm)
            )
            sign = 1.0 if metrics.initial_error_mm > 0 else -1.0
            ax_error.axhline(sign * threshold, color=colour, linewidth=0.6, linestyle=":")
            if metrics.our_time_s is not None:
                ax_error.plot(metrics.our_time_s, sign * threshold, "o", color=colour)
            if metrics.paper_time_s is not None:
                ax_error.axvline(metrics.paper_time_s, color=colour, linewidth=0.8, ls="--")
    ax_path.set(xlabel="Y (mm)", ylabel="Z (mm)", title="(A) reference and actual path")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(fontsize="small")
    ax_error.axhline(0.0, color="black", linewidth=0.6)
    ax_error.axvspan(
        CONVERGENCE_AFTER_S,
        max((float(r.t_s[-1]) for r in runs), default=CONVERGENCE_AFTER_S),
        color="0.92",
        zorder=0,
    )
    ax_error.set(
        xlabel="time (s)",
        ylabel="signed error (mm)",
        title="(B) position error (dots: ours; dashed: the paper's time; grey: steady window)",
    )
    ax_error.title.set_fontsize("small")
    ax_error.legend(fontsize="small")
    figure.suptitle(title)
    return _save(figure, path)


def plot_force_velocity(runs: Sequence[CaseRun], path: Path, title: str) -> Path:
    """Figs. 7–8: filtered MCF (left axis) and desired and actual tangential speed (right).

    One panel per run. Speeds are along the intended direction of motion, so, as in the
    paper, the desired speed is never negative whatever the force's sign.
    """
    figure = Figure(figsize=(12.0, 3.6 * max(1, len(runs))), layout="constrained")
    axes = figure.subplots(max(1, len(runs)), 1, squeeze=False)[:, 0]
    for letter, ax, run in zip("ABCDEFGH", axes, runs, strict=False):
        desired, actual = tangential_speeds(run)
        t_s = run.t_s
        ax.plot(t_s, run.columns["mcf_raw_n"], color="0.75", linewidth=0.5, label="MCF raw")
        ax.plot(t_s, run.columns["mcf_filtered_n"], color="tab:red", linewidth=1.0, label="MCF")
        ax.axhline(0.0, color="black", linewidth=0.5)
        ax.set_ylabel("MCF (N)", color="tab:red")
        speed_ax = ax.twinx()
        speed_ax.plot(t_s, desired, color="tab:blue", linewidth=1.0, label="desired speed")
        speed_ax.plot(t_s, actual, color="tab:green", linewidth=1.0, label="actual speed")
        speed_ax.set_ylabel("tangential speed (mm/s)", color="tab:blue")
        lines = ax.get_lines()[:2] + speed_ax.get_lines()
        ax.legend(
            lines,
            [line.get_label() for line in lines],
            fontsize="small",
            loc="upper left",
            bbox_to_anchor=(1.07, 1.0),
        )
        ax.set_title(f"({letter}) {_label(run)}", fontsize="medium")
        ax.set_xlabel("time (s)")
    figure.suptitle(title)
    return _save(figure, path)


def plot_speed_map(runs: Sequence[CaseRun], path: Path, title: str) -> Path:
    """The Eq. 20 check: actual speed against |filtered MCF| (each run shifted by its fitted
    lag), over the map ``tangential_speed`` of the runs' parameters."""
    figure = Figure(figsize=(7.0, 5.0), layout="constrained")
    ax = figure.subplots()
    largest_n = 1.0
    for colour, run in zip(_COLOURS, runs, strict=False):
        fitted = speed_map(run)
        step = max(1, fitted.force_n.size // 1500)
        ax.plot(
            fitted.force_n[::step],
            fitted.actual_mm_s[::step],
            ".",
            markersize=2.0,
            color=colour,
            alpha=0.6,
            label=f"{run.case.name} (lag {fitted.lag_s * 1000:.0f} ms, "
            f"r = {fitted.correlation:.3f})",
        )
        if fitted.force_n.size:
            largest_n = max(largest_n, float(np.max(fitted.force_n)))
    if runs:
        params = runs[0].config.params
        force = np.linspace(0.0, largest_n * 1.05, 400)
        ax.plot(
            force,
            [tangential_speed(float(f), params) for f in force],
            "k-",
            linewidth=1.5,
            label=f"Eq. 20: F_i {params.f_i_n:g} N, k_l {params.k_l_mm_per_n_s:g} mm/(N·s), "
            f"V_lm {params.v_lm_mm_s:g} mm/s",
        )
    ax.set(xlabel="|filtered MCF| (N)", ylabel="actual tangential speed (mm/s)")
    ax.legend(fontsize="small", markerscale=4.0)
    figure.suptitle(title)
    return _save(figure, path)


def plot_feedforward_comparison(
    plain: Sequence[CaseRun], feedforward: Sequence[CaseRun], path: Path, title: str
) -> Path:
    """Error over time of each case with plain FPVC and with the feed-forward, one panel per
    case, zoomed on ±10 mm so the steady error after 4 s is visible."""
    n = max(1, len(plain))
    columns = 2 if n > 1 else 1
    rows = (n + columns - 1) // columns
    figure = Figure(figsize=(6.0 * columns, 3.4 * rows), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False).ravel()
    for ax, a, b in zip(axes, plain, feedforward, strict=False):
        for run, colour, name in ((a, "tab:blue", "plain FPVC"), (b, "tab:orange", "feed-fwd")):
            metrics = trajectory_metrics(run)
            rms = metrics.rms_error_after_4s_mm
            rms_text = f", RMS after 4 s {rms:.2f} mm" if rms is not None else ""
            ax.plot(run.t_s, run.error_mm, color=colour, linewidth=1.0, label=name + rms_text)
        ax.axhline(0.0, color="black", linewidth=0.5)
        ax.axvspan(CONVERGENCE_AFTER_S, float(a.t_s[-1]), color="0.92", zorder=0)
        ax.set_ylim(-10.0, 10.0)
        ax.set(xlabel="time (s)", ylabel="signed error (mm)")
        ax.set_title(a.case.description or a.case.name, fontsize="medium")
        ax.legend(fontsize="small")
    for ax in axes[len(plain) :]:
        ax.set_visible(False)
    figure.suptitle(title)
    return _save(figure, path)
