"""The paper's Figs. 9–10 as data: features and score along one FPVC parameter at a time.

The paper's §3.3 varies one parameter of Eq. 20 while the other two stay at their defaults
(k_l, F_i, V_lm) and plots MAV, RMS, VAR, ZC and the questionnaire score against it, per mode.
:func:`sweep_series` picks those sessions out of any set of records — a simulated cohort (whose
plans are exactly these sweeps) or real sessions — and averages repeated levels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from participation.dataset import Mode, SessionRecord
from participation.errors import Array, DatasetError

__all__ = ["PARAMETERS", "SweepSeries", "sweep_series"]

Parameter = Literal["k_l_mm_per_n_s", "f_i_n", "v_lm_mm_s"]

PARAMETERS: Final[Mapping[Parameter, str]] = {
    "k_l_mm_per_n_s": "k_l, mm/(N·s)",
    "f_i_n": "F_i, N",
    "v_lm_mm_s": "V_lm, mm/s",
}
"""The swept parameters (SessionRecord attribute → axis label)."""


@dataclass(frozen=True)
class SweepSeries:
    """One parameter's sweep in one mode: a row per level, sorted by level.

    Attributes:
        parameter: the swept SessionRecord attribute.
        levels: the parameter's values.
        sessions: sessions averaged at each level.
        mav_n, rms_n, var_n2, zc: mean features at each level.
        score: mean questionnaire score at each level (NaN where no session was answered).
    """

    parameter: Parameter
    levels: Array
    sessions: Array
    mav_n: Array
    rms_n: Array
    var_n2: Array
    zc: Array
    score: Array


def _value(record: SessionRecord, parameter: Parameter) -> float:
    return float(getattr(record, parameter))


def sweep_series(
    records: Sequence[SessionRecord],
    mode: Mode,
    defaults: Mapping[Parameter, float],
    *,
    subject: str | None = None,
    tolerance: float = 1e-6,
) -> dict[Parameter, SweepSeries]:
    """Each parameter's sweep among ``records`` of ``mode`` (and ``subject``, if given).

    A session belongs to the sweep of parameter p when the other two parameters are at their
    ``defaults`` (within ``tolerance``); the all-defaults session belongs to all three.

    Raises:
        DatasetError: no session of that mode (and subject), or a parameter with fewer than two
            levels (no sweep to draw).
    """
    chosen = [r for r in records if r.mode == mode and (subject is None or r.subject == subject)]
    if not chosen:
        who = f" of subject {subject!r}" if subject is not None else ""
        raise DatasetError(f"no {mode} sessions{who} to draw")
    out: dict[Parameter, SweepSeries] = {}
    for parameter in PARAMETERS:
        others = [p for p in PARAMETERS if p != parameter]
        members = [
            r for r in chosen
            if all(abs(_value(r, p) - defaults[p]) <= tolerance for p in others)
        ]  # fmt: skip
        levels = sorted({round(_value(r, parameter), 9) for r in members})
        if len(levels) < 2:
            raise DatasetError(
                f"{mode}: {len(levels)} level(s) of {parameter} with the other parameters at "
                "their defaults; a sweep needs at least two"
            )
        columns: dict[str, list[float]] = {k: [] for k in ("n", "mav", "rms", "var", "zc", "s")}
        for level in levels:
            at = [r for r in members if abs(_value(r, parameter) - level) <= tolerance]
            scores = [r.score for r in at if r.score is not None]
            columns["n"].append(len(at))
            columns["mav"].append(float(np.mean([r.mav_n for r in at])))
            columns["rms"].append(float(np.mean([r.rms_n for r in at])))
            columns["var"].append(float(np.mean([r.var_n2 for r in at])))
            columns["zc"].append(float(np.mean([r.zc for r in at])))
            columns["s"].append(float(np.mean(scores)) if scores else float("nan"))
        out[parameter] = SweepSeries(
            parameter=parameter,
            levels=np.array(levels),
            sessions=np.array(columns["n"]),
            mav_n=np.array(columns["mav"]),
            rms_n=np.array(columns["rms"]),
            var_n2=np.array(columns["var"]),
            zc=np.array(columns["zc"]),
            score=np.array(columns["s"]),
        )
    return out
