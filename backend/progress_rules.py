"""The pure part of a subject's progress (``backend.progress``): which sessions trained, the
hip and knee angles a session's pedal positions put the leg through, and how a week's sessions
add up. No I/O: plain numbers in, plain numbers out.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from controller.leg import LegModel

MIN_TRAINED_ACTIVE_S: Final = 60.0
"""Active running time a session needs to count as training, s (see :func:`trained_verdict`)."""

MIN_TRAINED_CYCLES: Final = 1
"""Completed cycles a session needs to count as training (see :func:`trained_verdict`)."""

_ENDED_WORD: Final = {"completed": "ended", "aborted": "aborted", "fault": "faulted"}


def trained_verdict(status: str, summary: Mapping[str, Any] | None) -> tuple[bool, str | None]:
    """Whether an ended session trained, and in plain words why not.

    A session trains when it ran at least :data:`MIN_TRAINED_ACTIVE_S` (60 s) of active phase
    and completed at least :data:`MIN_TRAINED_CYCLES` (1) cycle. Why these: the MCF features,
    the cadence and the tracking error are averages over the active phase, and over a few
    seconds they describe the start-up transient (the Kalman filter settling, the pedal
    accelerating from rest), not the patient — one minute is several cycles at the protocol's
    8–10 cycles/min and well past the filter's settling; a session without a single completed
    cycle has no cadence at all. A session below either threshold would pull a trend line
    toward a figure that says nothing about the patient's progress, so the trends leave it
    out and list it instead.

    The active time is the summary's ``active_s``; a summary from a controller that did not
    report it falls back to the wall time (an upper bound: such a session may be counted as
    trained when its active phase was shorter, never the reverse).

    Returns:
        (True, None), or (False, the reason: e.g. "faulted after 1 s with 0 cycles").
    """
    ended = _ENDED_WORD.get(status, status)
    if summary is None:
        return False, f"{ended} without an end-of-session summary"
    active_s = _number(summary.get("active_s"))
    if active_s is None:
        active_s = _number(summary.get("wall_s"))
    if active_s is None:
        active_s = _number(summary.get("duration_s")) or 0.0
    cycles = int(_number(summary.get("cycles")) or 0)
    if active_s <= 0.0:
        return False, f"{ended} before the active phase"
    if active_s < MIN_TRAINED_ACTIVE_S or cycles < MIN_TRAINED_CYCLES:
        noun = "cycle" if cycles == 1 else "cycles"
        return False, f"{ended} after {active_s:.0f} s with {cycles} {noun}"
    return True, None


def _number(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def angles_deg(
    pedal_y_mm: npt.ArrayLike, pedal_z_mm: npt.ArrayLike, leg: LegModel
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Hip and knee flexion, degrees, for many pedal positions at once: the array form of
    ``controller.leg.estimate_angles`` (same geometry, same clamping out of reach, same knee
    solution), so a session's range reached is read as the control loop estimated it."""
    u = np.asarray(pedal_y_mm, dtype=np.float64) + leg.ankle_offset_y_mm - leg.hip_y_mm
    w = np.asarray(pedal_z_mm, dtype=np.float64) + leg.ankle_offset_z_mm - leg.hip_z_mm
    r2 = u * u + w * w
    r = np.sqrt(r2)
    t, c = leg.thigh_mm, leg.calf_mm
    cos_knee = np.clip((t * t + c * c - r2) / (2.0 * t * c), -1.0, 1.0)
    knee = 180.0 - np.degrees(np.arccos(cos_knee))
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_hip = np.clip((t * t + r2 - c * c) / (2.0 * t * r), -1.0, 1.0)
    thigh = np.where(r > 0.0, np.arctan2(w, u) + np.arccos(cos_hip), 0.0)
    hip = np.degrees(thigh) + 90.0
    hip = np.where(hip > 180.0, hip - 360.0, hip)
    return hip, knee


def iso_week(day: dt.date) -> tuple[str, dt.date]:
    """The ISO 8601 week of ``day``: its label ("2026-W51") and its Monday."""
    year, week, weekday = day.isocalendar()
    return f"{year}-W{week:02d}", day - dt.timedelta(days=weekday - 1)


@dataclass(frozen=True, slots=True)
class SessionFigures:
    """One trained session's figures as the weekly sums and means take them (None: unknown)."""

    active_s: float | None
    cycles: int | None
    work_j: float | None
    mechanics_active_s: float | None
    rms_error_mm: float | None
    mav_n: float | None
    rms_n: float | None
    var_n2: float | None
    zc: float | None
    hip_min_deg: float | None
    hip_max_deg: float | None
    knee_min_deg: float | None
    knee_max_deg: float | None
    score: float | None
    borg_cr10: float | None
    pain_nrs: float | None


_MEANS: Final = ("rms_error_mm", "mav_n", "rms_n", "var_n2", "zc", "score", "borg_cr10",
                 "pain_nrs")  # fmt: skip


def combine(sessions: Sequence[SessionFigures]) -> dict[str, float | int | None]:
    """What a set of trained sessions adds up to.

    - ``sessions``; ``active_min``, ``cycles`` and ``work_j``: sums (a session without the
      figure adds nothing; None when none has it);
    - ``mean_power_w``: the work over the active time it was done in (not a mean of means, so a
      short session weighs what it lasted);
    - ``cadence_rpm``: the cycles over the active minutes of the sessions that report both;
    - the features, the tracking error and the ratings: the mean over the sessions that have
      them (each session once: the typical session of the period);
    - the range reached: the least and the most angle over all of them.
    """
    result: dict[str, float | int | None] = {"sessions": len(sessions)}
    result["active_min"] = _sum(s.active_s for s in sessions)
    if result["active_min"] is not None:
        result["active_min"] /= 60.0
    cycles = _sum(s.cycles for s in sessions)
    result["cycles"] = None if cycles is None else int(cycles)
    result["work_j"] = _sum(s.work_j for s in sessions)
    worked = [s for s in sessions if s.work_j is not None and s.mechanics_active_s]
    worked_s = sum(s.mechanics_active_s or 0.0 for s in worked)
    result["mean_power_w"] = (
        sum(s.work_j or 0.0 for s in worked) / worked_s if worked_s > 0 else None
    )
    paced = [s for s in sessions if s.cycles is not None and s.active_s]
    paced_s = sum(s.active_s or 0.0 for s in paced)
    result["cadence_rpm"] = (
        sum(s.cycles or 0 for s in paced) * 60.0 / paced_s if paced_s > 0 else None
    )
    for name in _MEANS:
        values = [v for s in sessions if (v := getattr(s, name)) is not None]
        result[name] = sum(values) / len(values) if values else None
    result["hip_min_deg"] = _least(s.hip_min_deg for s in sessions)
    result["hip_max_deg"] = _most(s.hip_max_deg for s in sessions)
    result["knee_min_deg"] = _least(s.knee_min_deg for s in sessions)
    result["knee_max_deg"] = _most(s.knee_max_deg for s in sessions)
    return result


def _sum(values: Iterable[float | int | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(sum(known)) if known else None


def _least(values: Iterable[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return min(known) if known else None


def _most(values: Iterable[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return max(known) if known else None
