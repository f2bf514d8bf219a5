"""``SessionRun``: what one session accumulates in the control loop, tick by tick, and the
summary it ends with (the telemetry stage's session figures: cycles, distance, the active
phase's time, error and MCF features; in a segmented program the "active" figures are those of
its active and active-assisted segments, where the patient works)."""

from __future__ import annotations

import math
from typing import Final

from controller.approach import ApproachTracker
from controller.features import FeatureAccumulator
from controller.fpvc import CPMShuttle, Direction, FPVCParams
from controller.kinematics import Vec3
from controller.loop_events import PauseCause, SessionSummary
from controller.session import DEFAULT_ASSIST_MIN_SPEED_MM_S, SegmentSpec, SessionSpec
from controller.states import Phase, ProgramPhases, State
from controller.trajectory import CycleCounter, Trajectory

SEGMENT_PHASES: Final[dict[str, Phase]] = {
    "passive": Phase.PASSIVE,
    "active_assisted": Phase.ASSISTED,
    "active": Phase.ACTIVE,
}
"""A segment's training → the program phase (and telemetry phase code) it runs in."""

_OTHER: Final[dict[str, Direction]] = {"ccw": "cw", "cw": "ccw"}


def opposite(direction: Direction) -> Direction:
    """The other MOTomed direction."""
    return _OTHER[direction]


class SessionRun:
    """Everything one session accumulates, from its start until its summary.

    What the session runs with now, which segments, reversals and spasm responses change:
    ``params`` (FPVC), ``direction`` (MOTomed), ``passive_speed_mm_s`` and
    ``assist_min_speed_mm_s``; ``travel`` is the sign (±1 along the path's +tangent) of the
    pedal's last motion along the path. ``reverse_pending``: a therapist's reversal is
    bringing the pedal to rest before the direction flips; ``backoff``: a spasm's release is
    backing the pedal off along the path (``backoff_heading``, from ``backoff_from_mm`` of the
    path); ``flip_on_resume``: the spasm response "reverse" flips the direction when the hold
    ends. ``override`` is True while either plans instead of the program.
    """

    def __init__(
        self,
        spec: SessionSpec,
        k0: int,
        zc_threshold_n: float | None,
        approach: ApproachTracker | None = None,
    ) -> None:
        self.spec = spec
        self.session_id = spec.session_id
        self.trajectory: Trajectory = spec.trajectory.build()
        self.is_line = self.trajectory.kind == "line"
        self.params = spec.params
        self.k0 = k0
        segments = [
            (SEGMENT_PHASES[segment.training], max(1, spec.ticks(segment.duration_s)))
            for segment in spec.segments
        ]
        self.program = ProgramPhases(
            warmup_ticks=spec.ticks(spec.program.warmup_s),
            active_ticks=None if spec.duration_s is None else max(1, spec.ticks(spec.duration_s)),
            cycle_target=spec.cycle_target,
            cooldown_ticks=spec.ticks(spec.program.cooldown_s),
            approach=approach is not None,
            segments=segments or None,
        )
        self.direction: Direction = spec.direction
        self.passive_speed_mm_s = spec.program.passive_speed_mm_s
        self.assist_min_speed_mm_s = DEFAULT_ASSIST_MIN_SPEED_MM_S
        self.travel = -1 if spec.direction == "cw" and not self.is_line else 1
        self.override = False
        self.reverse_pending = False
        self.reverse_by: str | None = None
        self.reverse_request_id: str | None = None
        self.backoff = False
        self.backoff_heading = 1
        self.backoff_from_mm: float | None = None
        self.backoff_ticks_left = 0
        self.flip_on_resume = False
        self.working_cycles = 0
        self.approach = approach
        self.counter = CycleCounter.for_trajectory(self.trajectory)
        self.shuttle = CPMShuttle(self.trajectory.length_mm) if self.is_line else None
        self.features = (
            FeatureAccumulator() if zc_threshold_n is None else FeatureAccumulator(zc_threshold_n)
        )
        self.pause_cause: PauseCause | None = None
        self.resume_at_k = 0
        self.reduced_ticks_left = 0
        self.cycles_at_active_start: int | None = None
        self.active_ticks = 0
        self.distance_mm = 0.0
        self.active_distance_mm = 0.0
        self.error_sq_sum = 0.0
        self.error_count = 0
        self.spasms = 0
        self.safety_events = 0
        self.overruns = 0
        self.samples = 0
        self.last_tick = 0
        self.dropped_at_start = 0
        self.ended_at_k: int | None = None
        self.end_reason = ""
        self.prev_pedal: Vec3 | None = None

    def enter_segment(self, index: int) -> tuple[SegmentSpec, FPVCParams]:
        """Take on segment ``index``'s parameters, direction and speeds; returns the segment
        and the FPVC parameters in force before it."""
        segment = self.spec.segments[index]
        before = self.params
        if segment.params is not None:
            self.params = segment.params
        if segment.direction is not None and not self.is_line:
            self.direction = segment.direction
            self.travel = -1 if segment.direction == "cw" else 1
        if segment.training == "passive":
            self.passive_speed_mm_s = segment.passive_speed_mm_s(self.spec.program)
        elif segment.training == "active_assisted":
            self.assist_min_speed_mm_s = segment.assist_min_speed_mm_s()
        return segment, before

    def flip_direction(self) -> Direction | None:
        """Reverse the motion: a MOTomed session's direction (returned), a CPM shuttle's
        heading (None returned: a line has no direction to report)."""
        self.travel = -self.travel
        if self.shuttle is not None:
            self.shuttle.heading = -self.shuttle.heading
            return None
        self.direction = opposite(self.direction)
        return self.direction

    def start_backoff(self, ticks: int) -> None:
        """Begin backing the pedal off against its last motion along the path, for at most
        ``ticks`` (the back-off ends sooner when its distance is covered)."""
        self.backoff = True
        self.backoff_heading = -self.travel
        self.backoff_from_mm = None
        self.backoff_ticks_left = ticks
        self.override = True

    def end_backoff(self) -> None:
        self.backoff = False
        self.override = self.reverse_pending

    def path_distance_mm(self, along_mm: float, from_mm: float) -> float:
        """Distance along the path between two arc lengths, mm (the short way on a circle)."""
        d = abs(along_mm - from_mm)
        if not self.is_line:
            length = self.trajectory.length_mm
            if d > length / 2:
                d = length - d
        return d

    def add_tick(  # noqa: PLR0917 - every tick: positional floats are the cheapest hand-over
        self, pedal: Vec3, along_mm: float | None, moved: bool, active: bool,
        filtered_n: float, error_mm: float,
    ) -> int:  # fmt: skip
        """The telemetry stage's session figures for one tick; returns the cycle count.

        ``along_mm`` is the pedal's arc length on the path when it was located there outside
        the approach (None: the cycle counter does not move); ``moved`` is False when the
        pedal's position is unknown this tick (a kinematics error), ``active`` that the session
        runs in its active phase (the figures of the summary's ``active_*`` fields)."""
        counter = self.counter
        counter_before = counter.count
        cycles = counter.update(along_mm) if along_mm is not None else counter_before
        if moved:
            previous = self.prev_pedal
            if previous is not None:
                dx = pedal[0] - previous[0]
                dy = pedal[1] - previous[1]
                dz = pedal[2] - previous[2]
                step_mm = math.sqrt(dx * dx + dy * dy + dz * dz)
                self.distance_mm += step_mm
            else:
                step_mm = 0.0
            self.prev_pedal = pedal
            if active:
                if cycles != counter_before:
                    self.working_cycles += cycles - counter_before
                self.active_ticks += 1
                self.active_distance_mm += step_mm
                self.features.add(filtered_n)
                self.error_sq_sum += error_mm * error_mm
                self.error_count += 1
        return cycles

    def summary(
        self, final_state: State, period_s: float, telemetry_chunks: int, dropped_samples: int
    ) -> SessionSummary:
        """The end-of-session figures (``dropped_samples``: the buffer's count so far)."""
        features = self.features.features() if self.features.n_samples >= 2 else None
        approach = self.approach
        active_s = self.active_ticks * period_s
        if self.program.segmented:
            active_cycles = self.working_cycles  # cycles in active and assisted segments
        elif self.cycles_at_active_start is not None:
            active_cycles = self.counter.count - self.cycles_at_active_start
        else:
            active_cycles = 0
        return SessionSummary(
            session_id=self.session_id,
            mode=self.spec.mode,
            final_state=final_state,
            reason=self.end_reason or f"closed in state {final_state.value}",
            duration_s=(self.last_tick + 1) * period_s if self.samples else 0.0,
            active_s=active_s,
            cycles=self.counter.count,
            active_cycles=active_cycles,
            distance_mm=self.distance_mm,
            active_distance_mm=self.active_distance_mm,
            mean_speed_mm_s=self.active_distance_mm / active_s if active_s > 0.0 else 0.0,
            rms_error_mm=(
                math.sqrt(self.error_sq_sum / self.error_count) if self.error_count else 0.0
            ),
            features=features,
            first_tick=0,
            last_tick=self.last_tick,
            samples=self.samples,
            telemetry_chunks=telemetry_chunks,
            dropped_samples=dropped_samples - self.dropped_at_start,
            spasms=self.spasms,
            safety_events=self.safety_events,
            overruns=self.overruns,
            final_params=self.params,
            approach_s=None if approach is None else approach.running_s,
            approach_from_mm=None if approach is None else approach.first_plan.from_mm,
            approach_to_mm=None if approach is None else approach.first_plan.to_mm,
        )


__all__ = ["SessionRun"]
