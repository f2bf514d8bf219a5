"""The paper's Figs. 9–11 drawn from session records (PNG, matplotlib Agg, no pyplot state).

- :func:`plot_feature_sweeps` — Figs. 9 (MOTomed) and 10 (CPM): MAV, RMS, VAR, ZC and the
  questionnaire score against k_l, F_i and V_lm, one parameter varied at a time.
- :func:`plot_held_out` — Fig. 11: predicted against answered scores of each subject's held-out
  tasks (trained on the other two thirds), with the share within ±0.25 and ±0.5.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Final

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from participation.dataset import Mode, SessionRecord, build_dataset
from participation.errors import DatasetError
from participation.holdout import HeldOut, held_out_predictions
from participation.sweeps import PARAMETERS, Parameter, SweepSeries, sweep_series

__all__ = ["draw_figures", "plot_feature_sweeps", "plot_held_out"]

logger = logging.getLogger(__name__)

DPI: Final = 120
MODE_TITLE: Final = {"motomed": "MOTomed (circle)", "cpm": "CPM (line)"}


def _save(figure: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(path, dpi=DPI)
    logger.info("wrote %s", path)
    return path


def plot_feature_sweeps(
    series: Mapping[Parameter, SweepSeries], mode: Mode, who: str, path: Path
) -> Path:
    """Fig. 9/10-like panels: a column per parameter; rows MAV+RMS, VAR, ZC with the score.

    Args:
        series: :func:`participation.sweeps.sweep_series` of one mode.
        mode: the mode drawn (for the title).
        who: the subject's code, or a description of the sessions.
        path: the PNG to write.
    """
    figure = Figure(figsize=(12.0, 8.0), layout="constrained")
    axes = figure.subplots(3, len(PARAMETERS), squeeze=False)
    for column, (parameter, label) in enumerate(PARAMETERS.items()):
        s = series[parameter]
        top, middle, bottom = axes[0][column], axes[1][column], axes[2][column]
        top.plot(s.levels, s.mav_n, "o-", label="MAV")
        top.plot(s.levels, s.rms_n, "s-", label="RMS")
        top.set_ylabel("MCF, N")
        top.set_title(f"{chr(ord('A') + column)}: {label} varied")
        middle.plot(s.levels, s.var_n2, "^-", color="tab:green", label="VAR")
        middle.set_ylabel("VAR, N²")
        bottom.bar(s.levels, s.zc, width=0.6 * float(np.min(np.diff(s.levels))),
                   color="0.8", label="ZC")  # fmt: skip
        bottom.set_ylabel("ZC, crossings")
        bottom.set_xlabel(label)
        score_axis = bottom.twinx()
        score_axis.plot(s.levels, s.score, "D-", color="tab:red", label="score")
        score_axis.set_ylim(0.5, 5.5)
        score_axis.set_ylabel("participation score (1–5)", color="tab:red")
        for ax in (top, middle, bottom):
            ax.grid(alpha=0.3)
        if column == 0:
            top.legend(loc="upper left")
            middle.legend(loc="upper left")
            handles = [*bottom.get_legend_handles_labels()[0],
                       *score_axis.get_legend_handles_labels()[0]]  # fmt: skip
            bottom.legend(handles=handles, loc="upper left")
    figure.suptitle(
        f"{MODE_TITLE[mode]}: MCF features and participation score, {who} "
        "(one FPVC parameter varied, the others at their defaults)"
    )
    return _save(figure, path)


def plot_held_out(results: Sequence[tuple[str, HeldOut]], path: Path) -> Path:
    """Fig. 11-like panels: per subject, the answered and the predicted score of each held-out
    task, with the accuracy within ±0.25 and ±0.5 in the title.

    Args:
        results: (subject code, held-out predictions) per subject.
        path: the PNG to write.
    """
    figure = Figure(figsize=(4.2 * max(1, len(results)), 3.8), layout="constrained")
    axes = figure.subplots(1, max(1, len(results)), squeeze=False)[0]
    for index, (ax, (subject, held)) in enumerate(zip(axes, results, strict=False)):
        tasks = np.arange(1, held.actual.size + 1)
        ax.plot(tasks, held.actual, "o", markersize=8, label="actual")
        ax.plot(tasks, np.clip(held.predicted, 1.0, 5.0), "x-", label=f"predicted ({held.model})")
        ax.set_ylim(0.5, 5.5)
        ax.set_xticks(tasks)
        ax.set_xlabel("held-out task")
        ax.set_ylabel("participation score")
        ax.set_title(
            f"{chr(ord('A') + index)}: {subject} — within ±0.25 {100 * held.accuracy(0.25):.0f} %,"
            f" ±0.5 {100 * held.accuracy(0.5):.0f} %",
            fontsize=9,
        )
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    figure.suptitle(
        "Predicted against answered scores of held-out tasks "
        f"(trained on {results[0][1].n_train if results else 0} tasks per subject)"
    )
    return _save(figure, path)


def draw_figures(
    records: Sequence[SessionRecord],
    out_dir: Path,
    *,
    subjects: Sequence[str] | None = None,
    model_name: str = "pso-bp",
    seed: int = 0,
) -> list[Path]:
    """Figs. 9–10 for each subject of ``subjects`` (default: the first) and Fig. 11 for every
    subject with enough answered sessions; returns the files written.

    Raises:
        DatasetError: no answered session, or a subject without a sweep to draw.
        ModelError: an unknown model.
    """
    from controller.fpvc import DEFAULT_PARAMS  # noqa: PLC0415
    from participation.evaluate import make_models  # noqa: PLC0415

    answered = [r for r in records if r.score is not None]
    if not answered:
        raise DatasetError("no completed session with a questionnaire answer to draw")
    model = make_models([model_name], seed=seed)[0]
    defaults: dict[Parameter, float] = {
        "k_l_mm_per_n_s": DEFAULT_PARAMS.k_l_mm_per_n_s,
        "f_i_n": DEFAULT_PARAMS.f_i_n,
        "v_lm_mm_s": DEFAULT_PARAMS.v_lm_mm_s,
    }
    codes = list(dict.fromkeys(r.subject for r in answered))
    drawn = list(subjects) if subjects else codes[:1]
    written: list[Path] = []
    for subject in drawn:
        modes: tuple[tuple[int, Mode], ...] = ((9, "motomed"), (10, "cpm"))
        for figure_no, mode in modes:
            series = sweep_series(answered, mode, defaults, subject=subject)
            path = out_dir / f"fig{figure_no}_{mode}_features_{subject}.png"
            written.append(plot_feature_sweeps(series, mode, subject, path))
    data = build_dataset(answered)
    held_out = []
    for subject in codes:
        subset = data.for_subject(subject)
        if len(subset) >= 6:
            held_out.append((subject, held_out_predictions(model, subset, seed)))
    if held_out:
        path = out_dir / f"fig11_predicted_vs_actual_{model.name}.png"
        written.append(plot_held_out(held_out, path))
    return written
