"""A session's end-of-session summary: its time fields, and the rule that it is written once.

Both ways a controller reports a summary — ``POST /robot/sessions/{id}/summary`` and the robot
link's ``summary`` message — go through :func:`store_summary`, so they store the same shape and
obey the same rule:

- **Written once.** The first summary is stored; a resend with the same content is accepted
  again (idempotent: the controller resends until it is acknowledged) and re-checks the
  telemetry; a differing one is refused (:class:`SummaryConflict`, HTTP 409 / a link error)
  and audited as denied, so an ended session's figures cannot be rewritten.
- **Mechanics.** :class:`MechanicsTally` derives the patient's mechanical work (J) and mean power
  (W) over the active phase from the stored telemetry (``GET /sessions/{id}/mechanics``); they
  are not written into the controller's summary, which stays as it was reported.
- **Two times.** ``wall_s`` is the session's time from start to close, pauses and passive
  phases included; ``active_s`` the running time of the active phase, pauses excluded (null
  when the controller did not report it). ``duration_s`` is kept, equal to ``wall_s``, for
  readers written before the split.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from sqlalchemy.orm import Session

from backend.audit import Actor, record_denied
from backend.errors import Conflict
from backend.models import TrainingSession


class SummaryConflict(Conflict):
    """A second summary differs from the stored one (names the fields that differ)."""


def _same(stored: object, new: object) -> bool:
    if isinstance(stored, float | int) and isinstance(new, float | int):
        return math.isclose(stored, new, rel_tol=1e-12, abs_tol=1e-12)
    return stored == new


def with_times(features: dict[str, Any]) -> dict[str, Any]:
    """``features`` with ``wall_s``, ``active_s`` and ``duration_s`` filled consistently.

    Raises:
        ValueError: ``duration_s`` and ``wall_s`` are both given and differ, or ``active_s``
            exceeds the wall time.
    """
    result = dict(features)
    duration_s = result.get("duration_s")
    wall_s = result.get("wall_s")
    if wall_s is None:
        wall_s = duration_s
    elif duration_s is not None and not _same(duration_s, wall_s):
        raise ValueError("duration_s (kept for compatibility) must equal wall_s")
    active_s = result.get("active_s")
    if active_s is not None and wall_s is not None and active_s > wall_s + 1e-9:
        raise ValueError("active_s must not exceed wall_s")
    result["wall_s"] = wall_s
    result["duration_s"] = wall_s
    result["active_s"] = active_s
    return result


def differing_fields(stored: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The keys whose values differ between two summaries, sorted."""
    keys = set(stored) | set(new)
    return sorted(key for key in keys if not _same(stored.get(key), new.get(key)))


def store_summary(
    db: Session, *, row: TrainingSession, features: dict[str, Any], actor: Actor
) -> bool:
    """Store ``features`` as ``row``'s summary unless one is stored (not committed).

    Returns:
        True when it was stored now, False when the same summary was already there.
    Raises:
        SummaryConflict: a different summary is stored; the refusal is audited (committed)
            with the names of the differing fields, never their values.
    """
    if row.summary is None:
        row.summary = features
        return True
    changed = differing_fields(row.summary, features)
    if not changed:
        return False
    session_id = row.id
    record_denied(
        db,
        actor=actor,
        action="session.summary",
        object_type="session",
        object_id=session_id,
        detail={"reason": "summary already stored", "fields": changed},
    )
    raise SummaryConflict(
        f"session {session_id} already has a summary, which is written once; this one differs "
        f"in {', '.join(changed)}"
    )


ACTIVE_PHASE: Final = 1
"""The telemetry ``phase`` code of the active (FPVC) phase (``controller.states.Phase``)."""

WORKING_PHASES: Final = (1, 5)
"""Phase codes in which the patient works: the active phase (and active segments) and the
active-assisted segments (``controller.states.WORKING_PHASES``)."""


class MechanicsTally:
    """The patient's mechanical work and mean power over the active phase, from the stored
    telemetry, fed block by block in tick order (:meth:`add`).

    Work is force times the distance the pedal moved under it: W = Σ |F_k| · |P_k+1 − P_k|
    over consecutive active ticks (F: the filtered contact force, N; P: the pedal, mm; N·mm is
    mJ), i.e. ∫|F|·|v| dt. Mean power is W over the active time those steps cover. A gap in the
    ticks starts a new stretch (no step is invented across it); a non-finite sample adds
    nothing. Magnitudes, because under FPVC the pedal moves the way the patient pushes.
    """

    _COLUMNS = ("tick", "t_s", "pedal_x_mm", "pedal_y_mm", "pedal_z_mm", "mcf_filtered_n")

    def __init__(self) -> None:
        self.work_mj = 0.0
        self.active_s = 0.0
        self._last: dict[str, npt.NDArray[Any]] | None = None

    def add(self, columns: Mapping[str, npt.ArrayLike]) -> None:
        """Add one block: arrays ``tick``, ``t_s``, ``pedal_x_mm``/``_y_mm``/``_z_mm``,
        ``mcf_filtered_n`` and ``phase`` of equal length, after the previous block's."""
        block = {name: np.asarray(columns[name], dtype=np.float64) for name in self._COLUMNS}
        block["active"] = np.isin(np.asarray(columns["phase"]), WORKING_PHASES).astype(np.float64)
        if len(block["tick"]) == 0:
            return
        if self._last is not None:
            block = {name: np.concatenate((self._last[name], v)) for name, v in block.items()}
        self._last = {name: v[-1:] for name, v in block.items()}
        pos = np.stack((block["pedal_x_mm"], block["pedal_y_mm"], block["pedal_z_mm"]))
        step_mm = np.linalg.norm(np.diff(pos, axis=1), axis=0)
        force_n = np.abs(block["mcf_filtered_n"][:-1])
        active = block["active"] > 0
        ok = (np.diff(block["tick"]) == 1) & active[:-1] & active[1:]
        ok &= np.isfinite(step_mm) & np.isfinite(force_n)
        self.work_mj += float(np.sum(force_n[ok] * step_mm[ok]))
        self.active_s += float(np.sum(np.diff(block["t_s"])[ok]))

    def result(self) -> dict[str, float | None]:
        """``work_j`` (J), ``mean_power_w`` (W; None without active time) and ``active_s`` (the
        active time the steps cover, s)."""
        work_j = self.work_mj / 1000.0
        return {
            "work_j": work_j,
            "mean_power_w": work_j / self.active_s if self.active_s > 0 else None,
            "active_s": self.active_s,
        }
