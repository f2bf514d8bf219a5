"""The paper's experiments (Tian et al. 2024, §3.1–3.2) reproduced on the simulated robot.

Each experiment is a set of cases. A case is run by the real controller — ``ControlLoop`` with
its safety supervisor, Kalman filter and command limiter — driving a ``SimRobot`` with a
``VirtualPatient`` on the pedal, on a ``SimClock``, so a 10-s case takes well under a second of
CPU. The loop's telemetry (``controller.telemetry.TELEMETRY_COLUMNS``) is collected into numpy
arrays, from which the metrics below are computed offline (numpy is fine here: nothing of this
runs in a control tick).

**Trajectory measurement** (Figs. 5–6): the pedal starts off the path, at rest, and the patient
starts pedalling at its default cadence (8 cycles/min MOTomed, 10 CPM). The paper reports the
time for the signed error to reach 5 mm on the circle (2.91 s from +50 mm outside, 1.70 s from
−50 mm inside) and 10 % of the initial error on the line (2.35 s from −93.57 mm above,
2.31 s from +89.48 mm below). We report both criteria for every case, and the RMS and largest
error from 4 s on, where the paper says the error "decreases to a small range".

**Force and velocity** (Figs. 7–8): MOTomed clockwise and counter-clockwise, CPM forward and
backward, the pedal starting on the path. We report the filtered MCF, the desired and actual
tangential speeds, and the check of the Eq. 20 map: the actual speed should follow
``tangential_speed(MCF)`` after the actuators' lag, which is estimated as the delay that best
aligns the two.

Time 0 is the session start (the first running tick); errors are the signed errors of
``controller.trajectory`` (positive outside the circle, below the line), in mm.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from controller.clock import SimClock
from controller.device import DeviceConfig, load_default_device
from controller.fpvc import DEFAULT_PARAMS, Direction, FPVCParams, tangential_speed
from controller.kinematics import KinematicsError, Vec3, inverse
from controller.loop import ControlLoop, SessionSummary, run_session
from controller.robot.factory import sim_config_from_options
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.safety import SafetyEvent
from controller.session import ALLOWED_PERIODS_S, Mode, SessionSpec, TrajectorySpec
from controller.states import STATE_CODES, State, TransitionError
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS, TelemetryChunk
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Trajectory

__all__ = [
    "ABSOLUTE_THRESHOLD_MM",
    "CONVERGENCE_AFTER_S",
    "FORCE_VELOCITY_CASES",
    "RELATIVE_THRESHOLD",
    "TRAJECTORY_CASES",
    "CaseRun",
    "Criterion",
    "ExperimentCase",
    "ExperimentError",
    "ForceVelocityMetrics",
    "RunConfig",
    "SpeedMap",
    "TrajectoryMetrics",
    "arrays_from_chunks",
    "custom_case",
    "force_velocity_metrics",
    "run_case",
    "run_case_async",
    "run_cases",
    "speed_map",
    "tangential_speeds",
    "time_to_within",
    "trajectory_for",
    "trajectory_metrics",
    "validate_start",
]

logger = logging.getLogger(__name__)

Array = npt.NDArray[np.float64]

Criterion = Literal["5mm", "10pct"]
"""How the paper measures convergence: |error| ≤ 5 mm (circle) or ≤ 10 % of the initial error
(line)."""

CONVERGENCE_AFTER_S: Final = 4.0
"""The steady-state window starts here, s (the paper: "after about 4 s ... a small range")."""

ABSOLUTE_THRESHOLD_MM: Final = 5.0
"""The circle's convergence threshold on |error|, mm (the paper's Fig. 5B)."""

RELATIVE_THRESHOLD: Final = 0.1
"""The line's convergence threshold as a fraction of |initial error| (the paper's Fig. 6B)."""

VELOCITY_WINDOW_S: Final = 0.01
"""Half-width of the central difference that turns pedal positions into velocities, s: the
paper differentiates forward kinematics; over ±10 ms the 0.01 mm encoder quantum makes
< 1 mm/s of noise."""

MAX_MAP_LAG_S: Final = 0.3
"""Longest delay searched when aligning the actual speed with the Eq. 20 map, s."""

MAP_TOLERANCE_MM_S: Final = 0.5
"""A sample counts for the Eq. 20 check when the desired speed is this close to the map, mm/s."""

MOVING_SPEED_MM_S: Final = 5.0
"""Below this desired speed a sample does not count for the direction check, mm/s."""

_ARM_TICKS: Final = 100
"""Ticks allowed for the loop to enable and arm the simulated robot (it takes two)."""

_FINISH_MARGIN_S: Final = 5.0
"""Loop time allowed after a session's duration for its controlled stop and summary, s."""


def _max_session_s(spec: SessionSpec) -> float:
    """Loop time a session can take, s: its duration, the spasm pauses that do not count toward
    it (at most ``max_spasms`` + 1 before the streak ends the session, per window begun), and
    the controlled stop."""
    safety = spec.safety
    windows = 1 + math.floor((spec.duration_s or 0.0) / safety.spasm_window_s)
    pauses_s = windows * (safety.max_spasms + 1) * (safety.spasm_pause_s + safety.spasm_min_s)
    return (spec.duration_s or 0.0) + pauses_s + _FINISH_MARGIN_S


class ExperimentError(ValueError):
    """An experiment asked for something impossible; the message names the option."""


@dataclass(frozen=True)
class ExperimentCase:
    """One run of an experiment.

    Attributes:
        name: short identifier (``circle-outside``, ``cpm-forward`` …).
        mode: "motomed" (the circle) or "cpm" (the line).
        start_mm: where the pedal stands, at rest, when the session starts ({O-XYZ}, mm).
        direction: MOTomed turning direction seen from +X (ignored in CPM).
        description: what the case is, for tables and figure legends.
        figure: the paper's figure it reproduces ("5", "6", "7", "8"; "" for a custom case).
        paper_initial_error_mm: the initial error the paper prints, mm (None: not given).
        criterion: the paper's convergence criterion for this case (None: not a trajectory case).
        paper_time_s: the paper's convergence time under that criterion, s.
    """

    name: str
    mode: Mode
    start_mm: Vec3
    direction: Direction = "ccw"
    description: str = ""
    figure: str = ""
    paper_initial_error_mm: float | None = None
    criterion: Criterion | None = None
    paper_time_s: float | None = None


TRAJECTORY_CASES: Final[tuple[ExperimentCase, ...]] = (
    ExperimentCase(
        "circle-outside",
        "motomed",
        (0.0, -670.0, 620.0),
        description="MOTomed, start outside the circle (Fig. 5, group A)",
        figure="5",
        paper_initial_error_mm=50.0,
        criterion="5mm",
        paper_time_s=2.91,
    ),
    ExperimentCase(
        "circle-inside",
        "motomed",
        (0.0, -670.0, 520.0),
        description="MOTomed, start inside the circle (Fig. 5, group B)",
        figure="5",
        paper_initial_error_mm=-50.0,
        criterion="5mm",
        paper_time_s=1.70,
    ),
    ExperimentCase(
        "line-above",
        "cpm",
        (0.0, -725.0, 400.0),
        description="CPM, start above the line (Fig. 6)",
        figure="6",
        paper_initial_error_mm=-93.57,
        criterion="10pct",
        paper_time_s=2.35,
    ),
    ExperimentCase(
        "line-below",
        "cpm",
        (0.0, -720.0, 215.0),
        description="CPM, start below the line (Fig. 6)",
        figure="6",
        # The paper prints 89.48; the exact value is 89.4876 (DESIGN.md §5).
        paper_initial_error_mm=89.48,
        criterion="10pct",
        paper_time_s=2.31,
    ),
)
"""The four starts of Figs. 5–6 with the paper's convergence times."""

_CIRCLE_TOP_MM: Final = DEFAULT_CIRCLE.point_at(0.25)
_LINE_NEAR_END_MM: Final = DEFAULT_LINE.point_at(0.0)
_LINE_FAR_END_MM: Final = DEFAULT_LINE.point_at(1.0)

FORCE_VELOCITY_CASES: Final[tuple[ExperimentCase, ...]] = (
    ExperimentCase(
        "motomed-cw",
        "motomed",
        _CIRCLE_TOP_MM,
        direction="cw",
        description="MOTomed, clockwise (Fig. 7A)",
        figure="7",
    ),
    ExperimentCase(
        "motomed-ccw",
        "motomed",
        _CIRCLE_TOP_MM,
        direction="ccw",
        description="MOTomed, counter-clockwise (Fig. 7B)",
        figure="7",
    ),
    ExperimentCase(
        "cpm-forward",
        "cpm",
        _LINE_NEAR_END_MM,
        description="CPM, forward from the near end of the segment (Fig. 8A)",
        figure="8",
    ),
    ExperimentCase(
        "cpm-backward",
        "cpm",
        _LINE_FAR_END_MM,
        description="CPM, backward from the far end of the segment (Fig. 8B)",
        figure="8",
    ),
)
"""Figs. 7–8: the pedal starts on the path (circle top; the line segment's ends)."""


def trajectory_for(mode: Mode) -> Trajectory:
    """The paper's reference path of a mode (DESIGN.md §5): the circle or the line segment."""
    return DEFAULT_CIRCLE if mode == "motomed" else DEFAULT_LINE


def validate_start(start_mm: Vec3, mode: Mode, device: DeviceConfig) -> float:
    """Check that a start point can be run, and return its signed error, mm.

    The pedal must be reachable with every actuator inside its stroke less the device's
    margin, and no further from the path than the safety bound on the position error (else the
    supervisor would stop the session at its first tick).

    Raises:
        ExperimentError: naming ``--start`` and what is wrong.
    """
    coords = ", ".join(f"{c:g}" for c in start_mm)
    if not all(math.isfinite(c) for c in start_mm):
        raise ExperimentError(f"--start ({coords}) must be finite")
    geometry = device.geometry
    try:
        lengths = inverse(start_mm, geometry)
    except KinematicsError as exc:
        raise ExperimentError(f"--start ({coords}) mm is outside the workspace: {exc}") from exc
    margin = device.limits.stroke_margin_mm
    low, high = geometry.stroke_min_mm + margin, geometry.stroke_max_mm - margin
    for i, length in enumerate(lengths):
        if not low <= length <= high:
            raise ExperimentError(
                f"--start ({coords}) mm is outside the workspace: actuator {i + 1} would need "
                f"{length:.1f} mm, outside {low:g}–{high:g} mm (stroke less the {margin:g} mm "
                "margin)"
            )
    trajectory = trajectory_for(mode)
    error_mm = trajectory.signed_error(start_mm)
    bound_mm = device.limits.max_position_error_mm
    if trajectory.distance_mm(start_mm) > bound_mm:
        raise ExperimentError(
            f"--start ({coords}) mm is {trajectory.distance_mm(start_mm):.1f} mm from the "
            f"{trajectory.kind}: beyond the {bound_mm:g} mm position-error bound of the device"
        )
    return error_mm


def custom_case(start_mm: Vec3, mode: Mode, direction: Direction = "ccw") -> ExperimentCase:
    """A trajectory case from a start point given on the command line (no paper reference)."""
    coords = ", ".join(f"{c:g}" for c in start_mm)
    return ExperimentCase(
        f"custom-{mode}",
        mode,
        start_mm,
        direction=direction,
        description=f"{'MOTomed' if mode == 'motomed' else 'CPM'}, start ({coords}) mm",
    )


@dataclass(frozen=True)
class RunConfig:
    """How to run a case.

    Attributes:
        duration_s: simulated session length, s (the paper shows 10 s of each run).
        seed: seeds the sensor noise and the patient, so a run is reproducible.
        period_s: control period, s (0.002, 0.005 or 0.01).
        params: the FPVC parameters (feed-forward included).
        device: the robot; None = the default simulated device.
    """

    duration_s: float = 10.0
    seed: int = 0
    period_s: float = 0.002
    params: FPVCParams = DEFAULT_PARAMS
    device: DeviceConfig | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and 0.0 < self.duration_s <= 600.0):
            raise ExperimentError(
                f"--duration must be a number of seconds in (0, 600], got {self.duration_s}"
            )
        if not any(math.isclose(self.period_s, p, rel_tol=1e-9) for p in ALLOWED_PERIODS_S):
            allowed = ", ".join(f"{p:g}" for p in ALLOWED_PERIODS_S)
            raise ExperimentError(f"--period must be one of {allowed} s, got {self.period_s:g}")

    def with_feedforward(self, on: bool) -> RunConfig:
        """The same configuration with the planner's feed-forward switched on or off."""
        params = self.params.model_copy(update={"feedforward": on})
        return RunConfig(self.duration_s, self.seed, self.period_s, params, self.device)


@dataclass(frozen=True)
class CaseRun:
    """A case as it ran: its telemetry and what happened.

    Attributes:
        case: the case.
        config: how it was run.
        trajectory: the reference path.
        columns: telemetry column → array over the session's ticks (``TELEMETRY_COLUMNS``).
        safety_events: kind of every safety event of the session, in order.
        final_state: the controller state the session ended in ("stopped" when it ran its
            course; "fault"/"estop" when the supervisor stopped it).
        end_reason: why it ended (the session summary's reason).
        finished: False when the session had not ended in the time it could take (see
            ``run_case_async``) and the experiment stopped it.
    """

    case: ExperimentCase
    config: RunConfig
    trajectory: Trajectory
    columns: Mapping[str, npt.NDArray[Any]]
    safety_events: tuple[str, ...] = ()
    final_state: str = ""
    end_reason: str = ""
    finished: bool = True

    @property
    def t_s(self) -> Array:
        """Sample times since the session start, s."""
        return np.asarray(self.columns["t_s"], dtype=np.float64)

    @property
    def error_mm(self) -> Array:
        """Signed trajectory error of each sample's pedal position, mm.

        Recomputed from the recorded pedal positions (the paper's definition: the distance of
        the forward-kinematics position from the reference), so the metrics do not rest on the
        loop's own ``error_mm`` column (the tests check that the two agree).
        """
        trajectory = self.trajectory
        return np.array(
            [trajectory.signed_error((p[0], p[1], p[2])) for p in self.pedal_mm.tolist()]
        )

    @property
    def pedal_mm(self) -> Array:
        """Pedal positions, N × 3, mm in {O-XYZ}."""
        c = self.columns
        return np.column_stack((c["pedal_x_mm"], c["pedal_y_mm"], c["pedal_z_mm"])).astype(
            np.float64
        )


def arrays_from_chunks(chunks: Iterable[TelemetryChunk]) -> dict[str, npt.NDArray[Any]]:
    """Concatenate telemetry chunks (in order) into one array per column.

    Raises:
        ExperimentError: no samples, or the chunks' ticks do not run on without a gap.
    """
    parts: dict[str, list[npt.NDArray[Any]]] = {name: [] for name in COLUMN_NAMES}
    expected_tick: int | None = None
    for chunk in chunks:
        if expected_tick is not None and chunk.first_tick != expected_tick:
            raise ExperimentError(
                f"telemetry gap: chunk {chunk.seq} starts at tick {chunk.first_tick}, "
                f"expected {expected_tick}"
            )
        expected_tick = chunk.last_tick + 1
        for name, values in chunk.to_arrays().items():
            parts[name].append(values)
    if expected_tick is None:
        raise ExperimentError("the run recorded no telemetry")
    return {
        column.name: np.concatenate(parts[column.name]).astype(column.dtype)
        for column in TELEMETRY_COLUMNS
    }


# -- metrics ------------------------------------------------------------------------------------


def time_to_within(t_s: Array, error_mm: Array, threshold_mm: float) -> float | None:
    """First time |error| ≤ threshold, s, interpolated linearly between samples.

    Returns 0.0 if the first sample is already within, None if no sample ever is.
    """
    inside = np.abs(error_mm) <= threshold_mm
    hits = np.flatnonzero(inside)
    if hits.size == 0:
        return None
    i = int(hits[0])
    if i == 0:
        return float(t_s[0])
    a, b = abs(float(error_mm[i - 1])), abs(float(error_mm[i]))
    fraction = (a - threshold_mm) / (a - b) if a != b else 1.0
    return float(t_s[i - 1] + fraction * (t_s[i] - t_s[i - 1]))


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Convergence of one trajectory case (all errors signed, mm; times s since the start).

    Attributes:
        initial_error_mm: signed error of the start point (exact, from the trajectory).
        measured_initial_error_mm: signed error of the first telemetry sample (forward
            kinematics of quantised encoder lengths: within ±0.03 mm of the exact value).
        time_to_5mm_s: first time |error| ≤ 5 mm (None: never within the run).
        time_to_10pct_s: first time |error| ≤ 10 % of |initial error|.
        rms_error_after_4s_mm, max_abs_error_after_4s_mm, mean_error_after_4s_mm: over the
            samples from 4 s to the end (None: the run is shorter than 4 s).
        paper_time_s: the paper's time under the case's criterion (None: no reference).
        our_time_s: our time under the same criterion.
        deviation: our_time_s / paper_time_s − 1 (None without both).
        cycles: cycles completed in the run.
    """

    initial_error_mm: float
    measured_initial_error_mm: float
    time_to_5mm_s: float | None
    time_to_10pct_s: float | None
    rms_error_after_4s_mm: float | None
    max_abs_error_after_4s_mm: float | None
    mean_error_after_4s_mm: float | None
    paper_time_s: float | None
    our_time_s: float | None
    deviation: float | None
    cycles: int


def trajectory_metrics(run: CaseRun) -> TrajectoryMetrics:
    """Convergence times and steady error of a run (see ``TrajectoryMetrics``).

    Only the samples in the running state count: the controlled stop that follows the end of
    the session is not part of the experiment.
    """
    running = _running_mask(run)
    t_s = run.t_s[running]
    error_mm = run.error_mm[running]
    if t_s.size == 0:
        raise ExperimentError(f"case {run.case.name}: the session never ran ({run.end_reason})")
    initial_mm = run.trajectory.signed_error(run.case.start_mm)
    t5 = time_to_within(t_s, error_mm, ABSOLUTE_THRESHOLD_MM)
    t10 = time_to_within(t_s, error_mm, RELATIVE_THRESHOLD * abs(initial_mm))
    late = error_mm[t_s >= CONVERGENCE_AFTER_S - 1e-9]
    rms = max_abs = mean = None
    if late.size:
        rms = float(np.sqrt(np.mean(late * late)))
        max_abs = float(np.max(np.abs(late)))
        mean = float(np.mean(late))
    criterion = run.case.criterion
    ours = t5 if criterion == "5mm" else t10 if criterion == "10pct" else None
    paper = run.case.paper_time_s
    deviation = ours / paper - 1.0 if ours is not None and paper else None
    return TrajectoryMetrics(
        initial_error_mm=initial_mm,
        measured_initial_error_mm=float(error_mm[0]),
        time_to_5mm_s=t5,
        time_to_10pct_s=t10,
        rms_error_after_4s_mm=rms,
        max_abs_error_after_4s_mm=max_abs,
        mean_error_after_4s_mm=mean,
        paper_time_s=paper,
        our_time_s=ours,
        deviation=deviation,
        cycles=int(run.columns["cycles"][-1]),
    )


def _heading(run: CaseRun) -> Array:
    """Per sample, the direction of intended motion along +tangent (±1).

    MOTomed: the session's direction. CPM: the sign of the desired tangential velocity, or
    where that is zero, of the filtered force (push → forward).
    """
    n = run.t_s.size
    if run.case.mode == "motomed":
        return np.full(n, 1.0 if run.case.direction == "ccw" else -1.0)
    v_t = np.asarray(run.columns["v_t_mm_s"], dtype=np.float64)
    mcf = np.asarray(run.columns["mcf_filtered_n"], dtype=np.float64)
    sign = np.sign(v_t)
    fallback = np.where(mcf > 0.0, 1.0, -1.0)
    return np.where(sign != 0.0, sign, fallback)


def tangential_speeds(run: CaseRun) -> tuple[Array, Array]:
    """Desired and actual speed along the intended direction of motion, mm/s per sample.

    Desired: the planner's tangential velocity times the heading (≥ 0 by construction, as the
    paper plots it). Actual: the pedal velocity — a central difference of the forward-kinematics
    positions over ±``VELOCITY_WINDOW_S`` — projected on the path's tangent at the pedal, times
    the heading (negative when the pedal moves backwards).
    """
    t_s = run.t_s
    pedal = run.pedal_mm
    n = t_s.size
    half = max(1, round(VELOCITY_WINDOW_S / run.config.period_s))
    ahead = np.minimum(np.arange(n) + half, n - 1)
    behind = np.maximum(np.arange(n) - half, 0)
    dt = t_s[ahead] - t_s[behind]
    dt[dt == 0.0] = math.inf
    velocity = (pedal[ahead] - pedal[behind]) / dt[:, None]
    trajectory = run.trajectory
    tangents = np.array([trajectory.tangent((p[0], p[1], p[2])) for p in pedal.tolist()])
    along = np.einsum("ij,ij->i", velocity, tangents)
    heading = _heading(run)
    desired = heading * np.asarray(run.columns["v_t_mm_s"], dtype=np.float64)
    return desired, heading * along


@dataclass(frozen=True)
class SpeedMap:
    """The actual speed against the filtered force, beside the Eq. 20 map.

    Attributes:
        lag_s: the delay of the actual speed behind the map that aligns them best, s.
        force_n: |filtered MCF| at each (lag-shifted) sample, N.
        actual_mm_s: actual speed along the intended direction at those samples, mm/s.
        map_mm_s: ``tangential_speed`` of the force there, mm/s.
        fraction: the share of the run's samples the check used.
    """

    lag_s: float
    force_n: Array
    actual_mm_s: Array
    map_mm_s: Array
    fraction: float

    @property
    def rms_deviation_mm_s(self) -> float:
        """RMS of actual − map over the samples, mm/s."""
        d = self.actual_mm_s - self.map_mm_s
        return float(np.sqrt(np.mean(d * d))) if d.size else math.nan

    @property
    def correlation(self) -> float:
        """Pearson correlation of the actual speed with the map (1 = follows it exactly)."""
        if self.actual_mm_s.size < 2 or np.std(self.map_mm_s) == 0.0:
            return math.nan
        return float(np.corrcoef(self.actual_mm_s, self.map_mm_s)[0, 1])


def _running_mask(run: CaseRun) -> npt.NDArray[np.bool_]:
    running: npt.NDArray[np.bool_] = np.asarray(run.columns["state"]) == STATE_CODES["running"]
    return running


def _map_speeds(run: CaseRun, params: FPVCParams) -> Array:
    force = np.asarray(run.columns["mcf_filtered_n"], dtype=np.float64)
    return np.array([tangential_speed(float(f), params) for f in force.tolist()])


def speed_map(run: CaseRun) -> SpeedMap:
    """Align the actual speed with the Eq. 20 map of the filtered force (see ``SpeedMap``).

    Only samples where the planner commanded the map's speed count: running, and with the
    desired speed within ``MAP_TOLERANCE_MM_S`` of the map (this leaves out the CPM end
    approach, where the planner brakes whatever the force, and the speed cap). The lag searched
    is 0 to ``MAX_MAP_LAG_S`` in whole control periods; the actual speed at t is compared with
    the map at t − lag.
    """
    desired, actual = tangential_speeds(run)
    force = np.abs(np.asarray(run.columns["mcf_filtered_n"], dtype=np.float64))
    map_mm_s = _map_speeds(run, run.config.params)
    free = _running_mask(run) & (np.abs(desired - map_mm_s) <= MAP_TOLERANCE_MM_S)
    period = run.config.period_s
    n = map_mm_s.size
    best_rms, best_shift = math.inf, 0
    for shift in range(min(n - 1, round(MAX_MAP_LAG_S / period)) + 1):
        mask = free[: n - shift] & free[shift:]
        if not mask.any():
            continue
        d = actual[shift:][mask] - map_mm_s[: n - shift][mask]
        rms = float(np.sqrt(np.mean(d * d)))
        if rms < best_rms:
            best_rms, best_shift = rms, shift
    mask = free[: n - best_shift] & free[best_shift:]
    return SpeedMap(
        lag_s=best_shift * period,
        force_n=force[: n - best_shift][mask],
        actual_mm_s=actual[best_shift:][mask],
        map_mm_s=map_mm_s[: n - best_shift][mask],
        fraction=float(np.mean(mask)) if mask.size else 0.0,
    )


@dataclass(frozen=True)
class ForceVelocityMetrics:
    """Force and speed of one force-velocity case (forces N, speeds mm/s).

    Attributes:
        peak_push_n, peak_pull_n: largest and smallest filtered MCF (pull < 0).
        mean_desired_speed_mm_s, max_desired_speed_mm_s: of the planner's tangential speed.
        mean_actual_speed_mm_s: of the pedal along the intended direction.
        cadence_cpm: cycles per minute from the distance travelled along the path.
        desired_map_max_deviation_mm_s: largest |desired speed − Eq. 20 map of the filtered
            force| over running samples (0 unless the speed cap or a CPM end approach acted).
        map_lag_s, map_rms_deviation_mm_s, map_correlation, map_fraction: the ``SpeedMap``
            check of the actual speed (``map_fraction``: share of samples it used).
        direction_agreement: fraction of running samples with a desired speed above
            ``MOVING_SPEED_MM_S`` where the pedal actually moves in the intended direction.
    """

    peak_push_n: float
    peak_pull_n: float
    mean_desired_speed_mm_s: float
    max_desired_speed_mm_s: float
    mean_actual_speed_mm_s: float
    cadence_cpm: float
    desired_map_max_deviation_mm_s: float
    map_lag_s: float
    map_rms_deviation_mm_s: float
    map_correlation: float
    map_fraction: float
    direction_agreement: float


def force_velocity_metrics(run: CaseRun) -> ForceVelocityMetrics:
    """Force, speed and Eq. 20 map check of a run (see ``ForceVelocityMetrics``)."""
    desired, actual = tangential_speeds(run)
    running = _running_mask(run)
    force = np.asarray(run.columns["mcf_filtered_n"], dtype=np.float64)
    map_mm_s = _map_speeds(run, run.config.params)
    deviation = np.abs(desired - map_mm_s)[running]
    moving = running & (desired > MOVING_SPEED_MM_S)
    agreement = float(np.mean(actual[moving] > 0.0)) if moving.any() else math.nan
    trajectory = run.trajectory
    cycle_mm = trajectory.length_mm * (1.0 if trajectory.kind == "circle" else 2.0)
    duration_s = float(run.t_s[-1] - run.t_s[0]) or math.inf
    travelled_mm = float(np.sum(np.abs(actual[running]))) * run.config.period_s
    fitted = speed_map(run)
    return ForceVelocityMetrics(
        peak_push_n=float(np.max(force[running])) if running.any() else math.nan,
        peak_pull_n=float(np.min(force[running])) if running.any() else math.nan,
        mean_desired_speed_mm_s=float(np.mean(desired[running])) if running.any() else math.nan,
        max_desired_speed_mm_s=float(np.max(desired[running])) if running.any() else math.nan,
        mean_actual_speed_mm_s=float(np.mean(actual[running])) if running.any() else math.nan,
        cadence_cpm=60.0 * travelled_mm / cycle_mm / duration_s,
        desired_map_max_deviation_mm_s=float(np.max(deviation)) if deviation.size else math.nan,
        map_lag_s=fitted.lag_s,
        map_rms_deviation_mm_s=fitted.rms_deviation_mm_s,
        map_correlation=fitted.correlation,
        map_fraction=fitted.fraction,
        direction_agreement=agreement,
    )


# -- running ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Seeds:
    robot: int
    patient: int

    @classmethod
    def derive(cls, seed: int) -> _Seeds:
        # Independent streams for the sensor noise and the patient from one user-facing seed.
        rng = random.Random(seed)
        return cls(robot=rng.getrandbits(32), patient=rng.getrandbits(32))


def run_case(case: ExperimentCase, config: RunConfig | None = None) -> CaseRun:
    """Run one case on the simulated robot as fast as the CPU allows (synchronous wrapper of
    ``run_case_async``; not callable from inside a running event loop).

    Raises:
        ExperimentError: the start cannot be run (see ``validate_start``).
        SessionLimitError: the parameters exceed the device's hard caps (a ValueError).
    """
    return asyncio.run(run_case_async(case, config if config is not None else RunConfig()))


def run_cases(cases: Sequence[ExperimentCase], config: RunConfig) -> list[CaseRun]:
    """Run several cases, one after the other, each on a fresh robot, patient and clock."""
    return [run_case(case, config) for case in cases]


async def run_case_async(case: ExperimentCase, config: RunConfig) -> CaseRun:
    """Run one case inside a running event loop.

    Builds a ``SimClock``, a ``SimRobot`` (the device's simulator options) with the pedal placed
    at rest at the case's start and a ``VirtualPatient`` (default profile and cadence) on it,
    and a ``ControlLoop`` at the configured period; runs the loop until it is ready, starts the
    patient's task and a session of ``config.duration_s`` with the case's mode, path, direction
    and parameters, and runs it to its end (the program completes, the actuators come to rest,
    the summary is published). Returns the session's telemetry.

    Raises:
        ExperimentError: the start cannot be run, or the session did not run.
        SessionLimitError: the parameters exceed the device's hard caps (a ValueError).
    """
    device = config.device if config.device is not None else load_default_device()
    validate_start(case.start_mm, case.mode, device)
    trajectory = trajectory_for(case.mode)
    spec = SessionSpec(
        session_id=f"experiment-{case.name}",
        mode=case.mode,
        trajectory=TrajectorySpec(kind=trajectory.kind),
        direction=case.direction,
        params=config.params,
        duration_s=config.duration_s,
        period_s=config.period_s,
    )
    spec.validate_for(device)
    seeds = _Seeds.derive(config.seed)
    clock = SimClock()
    patient = VirtualPatient(seed=seeds.patient)
    robot = SimRobot(
        device, clock.now, patient=patient, config=sim_config_from_options(device), seed=seeds.robot
    )
    robot.place(case.start_mm)
    # Virtual time is never late: arm at the first healthy tick, as these figures always did.
    # No approach: the case's start is the experiment (the paper's convergence from it).
    loop = ControlLoop(
        robot, device, clock, period_s=config.period_s, arm_after_ticks=1, approach=False
    )
    # Arm first, so that the patient starts pushing when the session starts, not before.
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=_ARM_TICKS)
    if loop.state is not State.READY:
        raise ExperimentError(f"case {case.name}: the simulated robot did not become ready")
    patient.start_task(trajectory, case.mode, case.direction)
    max_s = _max_session_s(spec)
    unfinished = ""
    try:
        summary: SessionSummary = await run_session(loop, spec, max_s=max_s)
    except TimeoutError:
        # E.g. held in a spasm pause by a patient who never relaxes: stop it and keep the record.
        unfinished = f"not finished after {max_s:g} s (state {loop.state.value}), stopped: "
        try:
            loop.stop()
            summary = await run_session(loop, spec, max_s=_FINISH_MARGIN_S)
        except (TimeoutError, TransitionError) as exc:
            raise ExperimentError(
                f"case {case.name}: the session could not be ended: {exc}"
            ) from exc
    chunks = loop.telemetry.record.drain()
    events = loop.events.drain()
    safety = tuple(e.kind for e in events if isinstance(e, SafetyEvent))
    logger.debug(
        "case %s (feed-forward %s): %s after %.2f s, %d safety event(s)",
        case.name,
        "on" if config.params.feedforward else "off",
        summary.reason,
        summary.duration_s,
        len(safety),
    )
    return CaseRun(
        case=case,
        config=config,
        trajectory=trajectory,
        columns=arrays_from_chunks(chunks),
        safety_events=safety,
        final_state=summary.final_state.value,
        end_reason=unfinished + summary.reason,
        finished=not unfinished,
    )
