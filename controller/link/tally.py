"""What a session's telemetry and events add up to: the figures of its summary, kept by the
journal as the items pass through it, so that a session the controller did not see to its end
(the process died) can still be summarised from what it recorded.

``SessionTally`` follows the control loop's own bookkeeping (``controller.loop``) sample by
sample and in the same order of operations, so that over the same telemetry it reproduces the
loop's summary (tests/controller/link/test_journal.py checks it against a real session). Its
state is plain JSON (``to_json``/``from_json``) for the journal's checkpoints.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any, Final

from controller.features import ACCUMULATOR_STATE, FeatureAccumulator, FeatureError
from controller.link.messages import SummaryReport
from controller.states import PHASE_CODES, STATE_CODES
from controller.telemetry import TelemetryChunk

__all__ = ["SessionTally"]

_RUNNING: Final = STATE_CODES["running"]
_ACTIVE: Final = PHASE_CODES["active"]
_ASSISTED: Final = PHASE_CODES["assisted"]  # the patient works in active-assisted segments too


def _accumulator_state(accumulator: FeatureAccumulator) -> dict[str, Any]:
    # FeatureAccumulator keeps its whole state in these attributes; a checkpoint saves them as
    # they are (tests/controller/link/test_journal.py checks a restored one runs on identically).
    return {name: getattr(accumulator, name) for name in ACCUMULATOR_STATE}


def _restore_accumulator(state: dict[str, Any]) -> FeatureAccumulator:
    accumulator = FeatureAccumulator()
    if set(state) != set(ACCUMULATOR_STATE):
        raise ValueError(f"feature accumulator state has fields {sorted(state)}")
    for name, value in state.items():
        setattr(accumulator, name, value)
    return accumulator


@dataclass(slots=True)
class SessionTally:
    """What a session's journaled telemetry and events add up to, for its summary.

    It follows the control loop's own bookkeeping (``controller.loop``): features of the
    filtered MCF, the RMS error, the active distance and time over the samples recorded in
    state running and the active phase; the distance over every sample; cycles as last
    recorded. ``chunks`` and ``events`` count the items (highest seq + 1); ``dropped_samples``
    the ticks missing between the first and the last sample.
    """

    chunks: int = 0
    events: int = 0
    n_samples: int = 0
    first_tick: int | None = None
    last_tick: int | None = None
    period_s: float | None = None
    cycles: int = 0
    distance_mm: float = 0.0
    active_samples: int = 0
    active_distance_mm: float = 0.0
    error_sq_sum: float = 0.0
    last_pedal_mm: tuple[float, float, float] | None = None
    features: FeatureAccumulator = field(default_factory=FeatureAccumulator)

    def fold(self, chunk: TelemetryChunk) -> None:
        """Add a chunk's samples (chunks in seq order)."""
        arrays = chunk.to_arrays()
        ticks = arrays["tick"].tolist()
        states = arrays["state"].tolist()
        phases = arrays["phase"].tolist()
        xs = arrays["pedal_x_mm"].tolist()
        ys = arrays["pedal_y_mm"].tolist()
        zs = arrays["pedal_z_mm"].tolist()
        errors = arrays["error_mm"].tolist()
        forces = arrays["mcf_filtered_n"].tolist()
        last = self.last_pedal_mm
        for i in range(chunk.n_samples):
            x, y, z = xs[i], ys[i], zs[i]
            if last is None:
                step = 0.0
            else:
                dx, dy, dz = x - last[0], y - last[1], z - last[2]
                step = math.sqrt(dx * dx + dy * dy + dz * dz)
                self.distance_mm += step
            last = (x, y, z)
            working = phases[i] == _ACTIVE or phases[i] == _ASSISTED
            if states[i] == _RUNNING and working and math.isfinite(forces[i]):
                self.active_samples += 1
                self.active_distance_mm += step
                self.features.add(forces[i])
                self.error_sq_sum += errors[i] * errors[i]
        self.last_pedal_mm = last
        self.n_samples += chunk.n_samples
        if self.first_tick is None:
            self.first_tick = chunk.first_tick
        self.last_tick = chunk.last_tick
        self.chunks = max(self.chunks, chunk.seq + 1)
        self.cycles = int(arrays["cycles"][-1])
        for tick, t_s in zip(ticks, arrays["t_s"].tolist(), strict=True):
            if tick > 0:
                self.period_s = t_s / tick
                break

    def note_event(self, seq: int) -> None:
        self.events = max(self.events, seq + 1)

    def to_json(self) -> dict[str, Any]:
        return {
            "chunks": self.chunks,
            "events": self.events,
            "n_samples": self.n_samples,
            "first_tick": self.first_tick,
            "last_tick": self.last_tick,
            "period_s": self.period_s,
            "cycles": self.cycles,
            "distance_mm": self.distance_mm,
            "active_samples": self.active_samples,
            "active_distance_mm": self.active_distance_mm,
            "error_sq_sum": self.error_sq_sum,
            "last_pedal_mm": self.last_pedal_mm,
            "features": _accumulator_state(self.features),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SessionTally:
        """Raises ValueError/KeyError/TypeError on a malformed checkpoint."""
        pedal = data["last_pedal_mm"]
        return cls(
            chunks=int(data["chunks"]),
            events=int(data["events"]),
            n_samples=int(data["n_samples"]),
            first_tick=None if data["first_tick"] is None else int(data["first_tick"]),
            last_tick=None if data["last_tick"] is None else int(data["last_tick"]),
            period_s=None if data["period_s"] is None else float(data["period_s"]),
            cycles=int(data["cycles"]),
            distance_mm=float(data["distance_mm"]),
            active_samples=int(data["active_samples"]),
            active_distance_mm=float(data["active_distance_mm"]),
            error_sq_sum=float(data["error_sq_sum"]),
            last_pedal_mm=None if pedal is None else (float(pedal[0]), float(pedal[1]),
                                                       float(pedal[2])),
            features=_restore_accumulator(dict(data["features"])),
        )  # fmt: skip

    def report(self, final_state: str, reason: str) -> SummaryReport:
        """The summary of what was recorded (features None below two active samples)."""
        period = self.period_s or 0.0
        active_s = self.active_samples * period
        features = None
        if self.features.n_samples >= 2:
            with contextlib.suppress(FeatureError):
                features = self.features.features()
        spanned = 0 if self.first_tick is None or self.last_tick is None else (
            self.last_tick - self.first_tick + 1
        )  # fmt: skip
        return SummaryReport(
            final_state=final_state,
            reason=reason[:200],
            duration_s=0.0 if self.last_tick is None else (self.last_tick + 1) * period,
            cycles=max(0, self.cycles),
            distance_mm=self.distance_mm,
            mean_speed_mm_s=self.active_distance_mm / active_s if active_s > 0.0 else 0.0,
            rms_error_mm=(
                math.sqrt(self.error_sq_sum / self.active_samples) if self.active_samples else 0.0
            ),
            mav_n=None if features is None else features.mav_n,
            rms_n=None if features is None else features.rms_n,
            var_n2=None if features is None else features.var_n2,
            var_mean_removed_n2=None if features is None else features.var_mean_removed_n2,
            zc=None if features is None else features.zc,
            n_samples=self.n_samples,
            first_tick=self.first_tick,
            last_tick=self.last_tick,
            telemetry_chunks=self.chunks,
            events=self.events,
            dropped_samples=max(0, spanned - self.n_samples),
        )
