"""A virtual patient: the person on the pedal, for simulation, experiments and synthetic cohorts.

The patient only feels the robot. Each call of ``force_n`` gives it the pedal position and
velocity (mm, mm/s in {O-XYZ}); it answers with the contact force it applies along the sensor
axis (N, + = push). It never reads the FPVC parameters: the effort it spends follows from how
the robot responds to its force, which is how the trends of the paper's §3.3 emerge (a higher
F_i, a lower k_l or V_lm need more force for the same speed).

Behaviour model (one update per call, O(1), no allocation in the delay line):

- **Perception.** The patient perceives the pedal ``reaction_delay_s`` late: positions and
  velocities go through a preallocated ring buffer sampled at most every
  ``PERCEPTION_PERIOD_S``.
- **Goal.** Keep its cadence (cycles/min; default 8 for MOTomed, 10 for CPM, as in the paper):
  a target speed along the path = pace · cadence · cycle length / 60, where a MOTomed cycle is
  one turn of the circle and a CPM cycle is the segment forward and back. ``pace`` adapts after
  each completed cycle to the cycle time the patient measured (a person who falls behind speeds
  up), so turnarounds and dead centres are made up for.
- **Effort.** A PI controller on the perceived speed in the intended direction sets the force
  magnitude, limited by the current strength. Fatigue lowers the strength over a task by
  ``fatigue_per_min`` (fraction per minute); strength recovers between tasks.
- **Anti-windup.** Once the pedal has followed the patient in its current direction, a pedal
  that stops under its push (below 2 mm/s) is being held — a pause, a spasm hold, a stop. After
  0.5 s of pushing against it (at most 5 N harder than when it last moved) the patient rests
  (its effort fades with a 0.2 s time constant), then tries again for 0.5 s; each try may
  spend a quarter more effort than the last (up to 60 % of its strength), the first rest lasts
  1 s and the others 2 s, until the pedal moves: it neither winds its effort up through a
  hold nor gives up for good. A pedal that never moved keeps it straining (it cannot tell that from
  needing more force). And while the pedal follows but no longer speeds up with more force
  (the robot's speed cap, the reduced speed after a spasm), the effort stops a quarter plus
  5 N above the effort of the last clear gain in speed (over the fastest of 0.5–2 s before),
  and the integrator is clamped with it.
- **Sign.** MOTomed: push while the pedal's intended motion has a component away from the hip
  (the extension half of the circle), pull over the flexion half — the force crosses zero twice
  per cycle. CPM: push while heading forward (+d), pull while heading back; the patient turns
  when it perceives the end of the segment (or the pedal standing still near it).
- **Muscle.** The commanded force reaches the pedal through a first-order activation lag
  (``muscle_time_constant_s``), so sign changes take tens of milliseconds, as in Fig. 7.
- **Disturbances.** Coloured (Ornstein–Uhlenbeck) force noise of standard deviation
  ``noise_n``, a sinusoidal tremor, and spasms: involuntary push/pull plateaus of a given
  amplitude and duration, at listed times or at a Poisson rate (extensor spasms: push).

Hidden questionnaire model — the ground truth of synthetic cohorts. A participation model
under test must never read it (nor ``QuestionnaireAnswer.hidden``); it sees only the force
signal and the FPVC parameters.

    E      = mean |voluntary force| over the task, N (what the patient felt it spent)
    strain = fraction of the task spent at ≥ 90 % of the current strength
    short  = max(0, 1 − achieved cadence / target cadence)
    z      = ln(E / preferred_effort_n) / effort_tolerance + 3·short + 2·strain + ε,
             ε ~ N(0, answer_noise)
    score  = 1 + #{k ∈ (−1.5, −0.5, 0.5, 1.5) : z > k}
             1 boredom, 2 relaxation, 3 excitement, 4 stress, 5 frustration

So a task much easier than the patient likes is boring, one near the preferred effort is
exciting, and one that needs more than it likes — or more than it has — is frustrating.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, fields
from typing import Final, Literal, Protocol, get_args

from controller.kinematics import Vec3
from controller.trajectory import Trajectory, TrajectoryError

__all__ = [
    "DEFAULT_CADENCE_CPM",
    "FEELINGS",
    "PERCEPTION_PERIOD_S",
    "Feeling",
    "PatientError",
    "PatientProfile",
    "QuestionnaireAnswer",
    "QuestionnaireReasoning",
    "Spasm",
    "TaskMode",
    "TaskOutcome",
    "TaskRecord",
    "VirtualPatient",
    "sample_profile",
]

TaskMode = Literal["motomed", "cpm"]
Direction = Literal["ccw", "cw"]
Feeling = Literal["boredom", "relaxation", "excitement", "stress", "frustration"]

FEELINGS: Final[tuple[Feeling, ...]] = get_args(Feeling)
"""The questionnaire's feelings in score order 1–5 (the paper's §3.3)."""

DEFAULT_CADENCE_CPM: Final[dict[TaskMode, float]] = {"motomed": 8.0, "cpm": 10.0}
"""Cycles per minute the paper's subjects were asked to keep in each mode."""

PERCEPTION_PERIOD_S: Final = 0.001
"""The delay line samples the pedal at most this often (s); finer is beyond human bandwidth."""

_FACTORS_DT_TOLERANCE_S: Final = 1e-12
"""Steps closer than this (s) share their exact-discretisation factors."""
_SCORE_CUTS: Final = (-1.5, -0.5, 0.5, 1.5)
_SHORTFALL_WEIGHT: Final = 3.0
_STRAIN_WEIGHT: Final = 2.0
_STRAIN_FRACTION: Final = 0.9
_SPASM_RAMP_S: Final = 0.02
_SIGN_HYSTERESIS: Final = 0.02
_END_MARGIN_MM: Final = 3.0
_TURN_ZONE_FRACTION: Final = 0.1
_STALL_SPEED_FRACTION: Final = 0.1
_STALL_TIME_S: Final = 0.2
_PACE_LIMITS: Final = (0.7, 1.6)
_PACE_GAIN: Final = 0.5
_HELD_TRY_S: Final = 0.5
"""How long the patient pushes against a pedal that stopped before it rests, s (and how long
each new try lasts)."""
_HELD_REST_S: Final = 1.0
_HELD_REST_MAX_S: Final = 2.0
"""The first rest, s; each further one lasts twice as long, up to _HELD_REST_MAX_S (so a
pedal released during a rest is found moving again within that)."""
_HELD_ESCALATION: Final = 1.25
_HELD_MAX_FRACTION: Final = 0.6
"""Each try may spend this factor more effort than the last (the first: _GAIN_EFFORT_N over
the effort that last moved the pedal), up to _HELD_MAX_FRACTION of the strength."""
_RELAX_TIME_CONSTANT_S: Final = 0.2
"""Time constant of the effort's fading while resting, s."""
_GAIN_SPEED_FRACTION: Final = 0.02
_GAIN_SPEED_MM_S: Final = 0.5
"""A speed above the best one by this fraction plus mm/s counts as a gain."""
_GAIN_EFFORT_FRACTION: Final = 0.25
_GAIN_EFFORT_N: Final = 5.0
"""Effort beyond the effort of the last gain, as a fraction plus newtons, the patient spends
without a further gain."""
_GAIN_WINDOW_S: Final = 2.0
_GAIN_LAG_S: Final = 0.5
_GAIN_BLOCK_S: Final = 0.25
"""A gain is judged against the fastest speed between _GAIN_WINDOW_S and _GAIN_LAG_S ago (in
blocks of _GAIN_BLOCK_S): the lag spans the pedal's response to a change of effort, the window
spans the dips of the force's sign changes, so neither is mistaken for a gain."""
_MOVING_MM_S: Final = 2.0
"""Slower than this (mm/s) in the intended direction, the pedal counts as stopped."""


class PatientError(ValueError):
    """A patient profile or task that makes no sense; the message names the field."""


@dataclass(frozen=True)
class Spasm:
    """One involuntary contraction: a force plateau with 20 ms ramps.

    Attributes:
        at_s: onset, s after the task's first force sample.
        amplitude_n: plateau force, N, signed (+ push: extensor spasm; − pull: flexor spasm).
        duration_s: onset to end, s.
    """

    at_s: float
    amplitude_n: float
    duration_s: float = 0.4

    def __post_init__(self) -> None:
        _require_finite(self, "spasm")
        if self.at_s < 0.0:
            raise PatientError(f"spasm at_s must be ≥ 0 s, got {self.at_s}")
        if self.duration_s <= 2.0 * _SPASM_RAMP_S:
            raise PatientError(
                f"spasm duration_s must exceed {2.0 * _SPASM_RAMP_S} s (its ramps), "
                f"got {self.duration_s}"
            )


@dataclass(frozen=True)
class PatientProfile:
    """Who the virtual patient is. All forces in N, times in s, positions in mm ({O-XYZ}).

    Attributes:
        strength_n: the largest voluntary force at the start of a task.
        cadence_cpm: cycles per minute it tries to keep; None = the mode's default
            (``DEFAULT_CADENCE_CPM``: 8 MOTomed, 10 CPM).
        reaction_delay_s: perception delay.
        muscle_time_constant_s: first-order activation lag from intended to applied force.
        speed_kp_n_per_mm_s: proportional gain of the effort on the speed error, N per mm/s.
        speed_ki_n_per_mm: integral gain, N per mm of accumulated speed error.
        noise_n: standard deviation of the coloured force noise.
        noise_time_constant_s: correlation time of that noise.
        tremor_hz, tremor_n: frequency and amplitude of a sinusoidal tremor.
        fatigue_per_min: fraction of the strength lost per minute of a task.
        spasms: spasms at set times.
        spasm_rate_per_min: rate of random (Poisson) spasms; 0 = none.
        spasm_amplitude_n, spasm_duration_s: amplitude (push) and duration of random spasms.
        hip_mm: hip joint centre; the leg axis runs from here to the pedal.
        preferred_effort_n: hidden — the mean force the patient likes to spend (score 3).
        effort_tolerance: hidden — how far (natural log of the effort ratio) one questionnaire
            category spans.
        answer_noise: hidden — standard deviation of the questionnaire's latent noise.
    """

    strength_n: float = 150.0
    cadence_cpm: float | None = None
    reaction_delay_s: float = 0.15
    muscle_time_constant_s: float = 0.05
    speed_kp_n_per_mm_s: float = 0.1
    speed_ki_n_per_mm: float = 0.4
    noise_n: float = 1.0
    noise_time_constant_s: float = 0.1
    tremor_hz: float = 8.0
    tremor_n: float = 0.5
    fatigue_per_min: float = 0.005
    spasms: tuple[Spasm, ...] = ()
    spasm_rate_per_min: float = 0.0
    spasm_amplitude_n: float = 150.0
    spasm_duration_s: float = 0.4
    hip_mm: Vec3 = (0.0, -1350.0, 500.0)
    preferred_effort_n: float = 25.0
    effort_tolerance: float = 0.35
    answer_noise: float = 0.3

    def __post_init__(self) -> None:
        _require_finite(self, "profile")
        positive = (
            "strength_n",
            "muscle_time_constant_s",
            "noise_time_constant_s",
            "preferred_effort_n",
            "effort_tolerance",
            "spasm_duration_s",
        )
        non_negative = (
            "reaction_delay_s",
            "speed_kp_n_per_mm_s",
            "speed_ki_n_per_mm",
            "noise_n",
            "tremor_hz",
            "tremor_n",
            "spasm_rate_per_min",
            "spasm_amplitude_n",
            "answer_noise",
        )
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise PatientError(f"profile {name} must be > 0, got {getattr(self, name)}")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise PatientError(f"profile {name} must be ≥ 0, got {getattr(self, name)}")
        if self.cadence_cpm is not None and not 0.0 < self.cadence_cpm <= 60.0:
            raise PatientError(f"profile cadence_cpm must be in (0, 60], got {self.cadence_cpm}")
        if not 0.0 <= self.fatigue_per_min < 1.0:
            raise PatientError(
                f"profile fatigue_per_min must be in [0, 1), got {self.fatigue_per_min}"
            )
        if self.reaction_delay_s > 1.0:
            raise PatientError(
                f"profile reaction_delay_s must be ≤ 1 s, got {self.reaction_delay_s}"
            )
        if self.spasm_duration_s <= 2.0 * _SPASM_RAMP_S:
            raise PatientError(
                f"profile spasm_duration_s must exceed {2.0 * _SPASM_RAMP_S} s, "
                f"got {self.spasm_duration_s}"
            )
        if len(self.hip_mm) != 3:
            raise PatientError(f"profile hip_mm must have 3 coordinates, got {self.hip_mm}")


def _require_finite(obj: object, what: str) -> None:
    for item in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, item.name)
        values = value if isinstance(value, tuple) else (value,)
        for element in values:
            if isinstance(element, Spasm) or element is None:
                continue
            if isinstance(element, bool) or not isinstance(element, int | float):
                raise PatientError(f"{what} {item.name} must be a number, got {value!r}")
            if not math.isfinite(element):
                raise PatientError(f"{what} {item.name} must be finite, got {value!r}")


class TaskRecord(Protocol):
    """What the patient is told about a finished task: anything with these two attributes
    (``TaskOutcome``, or the control loop's ``SessionSummary``)."""

    @property
    def duration_s(self) -> float:
        """Time of the task, s."""
        ...

    @property
    def cycles(self) -> int:
        """Cycles completed (the session's count)."""
        ...


@dataclass(frozen=True)
class TaskOutcome:
    """A plain ``TaskRecord``.

    Attributes:
        duration_s: time of the task, s.
        cycles: cycles completed (the session's count).
    """

    duration_s: float
    cycles: int


@dataclass(frozen=True)
class QuestionnaireReasoning:
    """Hidden: why the patient answered as it did (ground truth; never a model input).

    Attributes:
        effort_n: mean |voluntary force| over the task, N.
        effort_ratio: effort_n / preferred_effort_n.
        shortfall: max(0, 1 − achieved / target cadence).
        strain: fraction of the task at ≥ 90 % of its current strength.
        achieved_cadence_cpm, target_cadence_cpm: cycles per minute.
        noise: the latent noise drawn for this answer.
        latent: the latent score z before the ordinal cut.
    """

    effort_n: float
    effort_ratio: float
    shortfall: float
    strain: float
    achieved_cadence_cpm: float
    target_cadence_cpm: float
    noise: float
    latent: float


@dataclass(frozen=True)
class QuestionnaireAnswer:
    """The patient's answer to the post-task questionnaire (the paper's §3.3).

    Attributes:
        feeling: boredom, relaxation, excitement, stress or frustration.
        score: participation score 1–5 in that order.
        hidden: the patient's private reasoning; kept out of repr and comparisons, and never to
            be read by a participation model.
    """

    feeling: Feeling
    score: int
    hidden: QuestionnaireReasoning = field(repr=False, compare=False)


class _DelayLine:
    """Pedal position and velocity seen ``delay_s`` late; fixed capacity, amortised O(1).

    The ring keeps references to the caller's (immutable) tuples, so nothing is copied or
    allocated per sample.
    """

    __slots__ = (
        "_delay_s",
        "_last_push_s",
        "_pedals",
        "_read",
        "_size",
        "_times",
        "_velocities",
        "_written",
    )

    def __init__(self, delay_s: float) -> None:
        self._delay_s = delay_s
        self._size = math.ceil(delay_s / PERCEPTION_PERIOD_S) + 4
        zero: Vec3 = (0.0, 0.0, 0.0)
        self._times = [0.0] * self._size
        self._pedals = [zero] * self._size
        self._velocities = [zero] * self._size
        self._written = 0
        self._read = 0
        self._last_push_s = -math.inf

    def reset(self) -> None:
        self._written = 0
        self._read = 0
        self._last_push_s = -math.inf

    def see(self, t_s: float, pedal_mm: Vec3, velocity_mm_s: Vec3) -> tuple[Vec3, Vec3]:
        """Record the pedal at ``t_s`` (at most every PERCEPTION_PERIOD_S) and return the newest
        sample at least ``delay_s`` old (the oldest kept one if none is)."""
        size = self._size
        written = self._written
        times = self._times
        if not written or t_s - self._last_push_s >= PERCEPTION_PERIOD_S:
            slot = written % size
            times[slot] = t_s
            self._pedals[slot] = pedal_mm
            self._velocities[slot] = velocity_mm_s
            written += 1
            self._written = written
            self._last_push_s = t_s
            if written - self._read > size:
                self._read = written - size
        horizon = t_s - self._delay_s
        read = self._read
        while read + 1 < written and times[(read + 1) % size] <= horizon:
            read += 1
        self._read = read
        slot = read % size
        return self._pedals[slot], self._velocities[slot]


class _LaggedMax:
    """The largest value seen between ``window_s`` and ``lag_s`` seconds ago, kept as the
    maxima of blocks of ``block_s``; O(1) per value, no allocation."""

    __slots__ = ("_block_end_s", "_block_max", "_block_s", "_blocks", "_index", "_lag", "_max")

    def __init__(self, window_s: float, lag_s: float, block_s: float) -> None:
        self._block_s = block_s
        self._blocks = [-math.inf] * max(1, round((window_s - lag_s) / block_s))
        self._lag = [-math.inf] * max(0, round(lag_s / block_s))
        self.reset()

    def reset(self) -> None:
        blocks = self._blocks
        for i in range(len(blocks)):
            blocks[i] = -math.inf
        lag = self._lag
        for i in range(len(lag)):
            lag[i] = -math.inf
        self._index = 0
        self._block_end_s = math.nan
        self._block_max = -math.inf
        self._max = -math.inf

    def update(self, t_s: float, value: float) -> float:
        """Add ``value`` seen at ``t_s`` (s, non-decreasing); return the lagged maximum."""
        if not t_s < self._block_end_s:  # a block ended (or the first value: NaN)
            self._close_blocks(t_s)
        self._block_max = max(self._block_max, value)
        return self._max

    def _close_blocks(self, t_s: float) -> None:
        if self._block_end_s != self._block_end_s:
            self._block_end_s = t_s + self._block_s
            return
        blocks = self._blocks
        lag = self._lag
        while t_s >= self._block_end_s:
            # The newest block enters the lag line; the one leaving it enters the window.
            if lag:
                leaving = lag[0]
                lag[:-1] = lag[1:]
                lag[-1] = self._block_max
            else:
                leaving = self._block_max
            blocks[self._index] = leaving
            self._index = (self._index + 1) % len(blocks)
            self._block_max = -math.inf
            self._block_end_s += self._block_s
            if t_s - self._block_end_s > self._block_s * (len(blocks) + len(lag)):
                # A long gap: everything in the window is older than the window.
                self.reset()
                self._block_end_s = t_s + self._block_s
                return
        self._max = max(blocks)


class VirtualPatient:
    """A simulated person pedalling the HE-LRR (see the module docstring for the model).

    Args:
        profile: who the patient is.
        seed: seeds the patient's own random stream (noise, tremor phase, spasms, answers), so
            a run is reproducible.
    """

    def __init__(self, profile: PatientProfile | None = None, seed: int = 0) -> None:
        self.profile = profile if profile is not None else PatientProfile()
        self._rng = random.Random(seed)
        self._delay = _DelayLine(self.profile.reaction_delay_s)
        self._recent = _LaggedMax(_GAIN_WINDOW_S, _GAIN_LAG_S, _GAIN_BLOCK_S)
        self._trajectory: Trajectory | None = None
        self._mode: TaskMode = "motomed"
        self._direction_sign = 1.0
        self._cadence_cpm = 0.0
        self._cycle_mm = 1.0
        self._output_n = 0.0
        self._noise_n = 0.0
        self._tremor_phase_rad = self._rng.uniform(0.0, 2.0 * math.pi)
        self._tremor_rad_s = 2.0 * math.pi * self.profile.tremor_hz
        self._fatigue_rate_per_s = math.log1p(-self.profile.fatigue_per_min) / 60.0
        self._target_mm_s = 0.0
        self._factors_dt_s = math.nan
        self._noise_decay = 0.0
        self._noise_gain = 0.0
        self._muscle_blend = 0.0
        self._relax_decay = 1.0
        self._reset_task_state()

    def _reset_task_state(self) -> None:
        self._t0_s: float | None = None
        self._task_t0_s = 0.0
        self._engaged = False
        self._held_s = 0.0
        self._hold_tries = 0
        self._hold_resting = False
        self._hold_phase_end_s = _HELD_TRY_S
        self._moving_effort_n = 0.0
        self._gain_effort_n = 0.0
        self._effort_n = 0.0
        self._recent.reset()
        self._t_last_s = -math.inf
        self._integral_n = 0.0
        self._muscle_n = 0.0
        self._sign = 0.0
        self._hold_until_s = -math.inf
        self._pace = 1.0
        self._progress = 0.0
        self._cycle_start_s = 0.0
        self._cycles = 0
        self._stalled_s = 0.0
        self._effort_ns = 0.0
        self._strain_s = 0.0
        self._task_s = 0.0
        self._spasm_index = 0
        self._spasm_start_s = math.inf
        self._spasm_end_s = -math.inf
        self._spasm_amplitude_n = 0.0
        self._next_random_spasm_s = math.inf
        self._spasm_check_s = math.inf
        self._delay.reset()

    # -- task ---------------------------------------------------------------------------------

    def start_task(
        self,
        trajectory: Trajectory,
        mode: TaskMode,
        direction: Direction = "ccw",
        cadence_cpm: float | None = None,
    ) -> None:
        """Begin a task: follow ``trajectory`` in ``mode``; strength and experience reset.

        Args:
            trajectory: the path the robot constrains the pedal to (a circle for MOTomed, a
                line segment for CPM).
            mode: "motomed" (turn the circle in ``direction``) or "cpm" (forward and back).
            direction: MOTomed turning direction seen from +X; ignored in CPM.
            cadence_cpm: cycles per minute to keep; None = the profile's, else the mode's
                default.

        Raises:
            PatientError: a mode that does not fit the trajectory, or a bad cadence.
        """
        expected = "circle" if mode == "motomed" else "line"
        if mode not in get_args(TaskMode):
            raise PatientError(f"task mode must be one of {get_args(TaskMode)}, got {mode!r}")
        if trajectory.kind != expected:
            raise PatientError(f"task mode {mode!r} needs a {expected}, got a {trajectory.kind}")
        if direction not in get_args(Direction):
            raise PatientError(
                f"task direction must be one of {get_args(Direction)}, got {direction!r}"
            )
        cadence = cadence_cpm if cadence_cpm is not None else self.profile.cadence_cpm
        if cadence is None:
            cadence = DEFAULT_CADENCE_CPM[mode]
        if not (math.isfinite(cadence) and 0.0 < cadence <= 60.0):
            raise PatientError(f"task cadence_cpm must be in (0, 60], got {cadence}")
        self._trajectory = trajectory
        self._mode = mode
        self._direction_sign = 1.0 if direction == "ccw" or mode == "cpm" else -1.0
        self._cadence_cpm = cadence
        self._cycle_mm = trajectory.length_mm * (1.0 if mode == "motomed" else 2.0)
        self._target_mm_s = cadence * self._cycle_mm / 60.0
        self._reset_task_state()

    @property
    def in_task(self) -> bool:
        """True between ``start_task`` and the next ``end_task``."""
        return self._trajectory is not None

    def end_task(self) -> None:
        """Stop pedalling (the feet stay on the pedal: noise and tremor remain)."""
        self._trajectory = None

    @property
    def cycles(self) -> int:
        """Cycles the patient counted itself in the current task."""
        return self._cycles

    @property
    def target_speed_mm_s(self) -> float:
        """The speed along the path the patient currently aims for, mm/s (0 outside a task)."""
        if self._trajectory is None:
            return 0.0
        return self._pace * self._target_mm_s

    # -- the force ----------------------------------------------------------------------------

    def force_n(self, t_s: float, pedal_mm: Vec3, pedal_velocity_mm_s: Vec3) -> float:
        """The contact force the patient applies now.

        Args:
            t_s: time, s, non-decreasing across calls (a repeated time returns the same force).
            pedal_mm: pedal centre in {O-XYZ}, mm.
            pedal_velocity_mm_s: pedal velocity in {O-XYZ}, mm/s.

        Returns:
            force along the sensor axis, N, + = push.
        """
        last_s = self._t_last_s
        if t_s <= last_s:
            return self._output_n
        self._t_last_s = t_s
        profile = self.profile
        if last_s == -math.inf:
            dt_s = 0.0
            self._noise_n = profile.noise_n * self._rng.gauss(0.0, 1.0)
        else:
            dt_s = t_s - last_s
            # Steps of one period differ in their last bits (t = k·T in floats): the factors of
            # a step within _FACTORS_DT_TOLERANCE_S are the same to far below any noise.
            ddt = dt_s - self._factors_dt_s
            if not -_FACTORS_DT_TOLERANCE_S < ddt < _FACTORS_DT_TOLERANCE_S:
                self._set_factors(dt_s)
            self._noise_n = self._noise_n * self._noise_decay + self._noise_gain * self._rng.gauss(
                0.0, 1.0
            )
        output_n = self._noise_n
        if profile.tremor_n:
            output_n += profile.tremor_n * math.sin(
                self._tremor_rad_s * t_s + self._tremor_phase_rad
            )
        if self._trajectory is not None:
            if self._t0_s is None:
                self._begin(t_s)
            output_n += self._voluntary(t_s, dt_s, pedal_mm, pedal_velocity_mm_s)
            if t_s >= self._spasm_check_s:
                output_n += self._spasm_force(t_s)
        self._output_n = output_n
        return output_n

    def _set_factors(self, dt_s: float) -> None:
        # Exact discretisations for a step dt; calls usually come at one fixed period.
        profile = self.profile
        decay = math.exp(-dt_s / profile.noise_time_constant_s)
        self._noise_decay = decay
        self._noise_gain = profile.noise_n * math.sqrt(1.0 - decay * decay)
        self._muscle_blend = 1.0 - math.exp(-dt_s / profile.muscle_time_constant_s)
        self._relax_decay = math.exp(-dt_s / _RELAX_TIME_CONSTANT_S)
        self._factors_dt_s = dt_s

    def _begin(self, t_s: float) -> None:
        self._t0_s = t_s
        self._task_t0_s = t_s
        self._cycle_start_s = t_s
        rate = self.profile.spasm_rate_per_min
        if rate > 0.0:
            self._next_random_spasm_s = t_s + self._rng.expovariate(rate / 60.0)
        self._schedule_spasm_check()

    def _voluntary(self, t_s: float, dt_s: float, pedal_mm: Vec3, velocity_mm_s: Vec3) -> float:
        trajectory = self._trajectory
        assert trajectory is not None
        profile = self.profile
        seen_mm, seen_velocity = self._delay.see(t_s, pedal_mm, velocity_mm_s)
        try:
            tx, ty, tz = trajectory.tangent(seen_mm)
        except TrajectoryError:
            # On the circle's axis the path direction is undefined: a person there has no
            # motion to follow, so it rests until the robot brings the pedal off the axis.
            return 0.0
        along_speed = seen_velocity[0] * tx + seen_velocity[1] * ty + seen_velocity[2] * tz
        target_mm_s = self._pace * self._target_mm_s
        old_sign = self._sign

        if self._mode == "motomed":
            heading = self._direction_sign
            speed = heading * along_speed
            hip = profile.hip_mm
            hx = seen_mm[0] - hip[0]
            hy = seen_mm[1] - hip[1]
            hz = seen_mm[2] - hip[2]
            norm = math.sqrt(hx * hx + hy * hy + hz * hz) or 1.0
            # > 0 while the intended motion has a component away from the hip: extension.
            extension = heading * (tx * hx + ty * hy + tz * hz) / norm
            sign = old_sign
            if sign == 0.0:
                sign = 1.0 if extension >= 0.0 else -1.0
            elif sign > 0.0 and extension < -_SIGN_HYSTERESIS:
                sign = -1.0
            elif sign < 0.0 and extension > _SIGN_HYSTERESIS:
                sign = 1.0
        else:
            along_mm = trajectory.along_mm(seen_mm)
            length_mm = trajectory.length_mm
            sign = old_sign
            if sign == 0.0:
                sign = -1.0 if along_mm >= length_mm - _END_MARGIN_MM else 1.0
            speed = sign * along_speed
            if speed < _STALL_SPEED_FRACTION * target_mm_s:
                self._stalled_s += dt_s
            else:
                self._stalled_s = 0.0
            zone_mm = _TURN_ZONE_FRACTION * length_mm
            stalled = self._stalled_s >= _STALL_TIME_S
            if sign > 0.0 and (
                along_mm >= length_mm - _END_MARGIN_MM
                or (stalled and along_mm >= length_mm - zone_mm)
            ):
                sign = -1.0
            elif sign < 0.0 and (along_mm <= _END_MARGIN_MM or (stalled and along_mm <= zone_mm)):
                sign = 1.0
            heading = sign
        if sign != old_sign:
            if old_sign != 0.0:
                # A turnaround is expected to be slow: do not wind the effort up through it.
                self._hold_until_s = (
                    t_s + profile.reaction_delay_s + 3.0 * profile.muscle_time_constant_s
                )
                self._stalled_s = 0.0
            self._sign = sign
            # A new direction: the pedal has yet to follow the patient in it.
            self._engaged = False

        # Anti-windup, 1: once the pedal has followed the patient (engaged), a pedal that stops
        # under its push is being held by the robot (a pause, a spasm hold, a stop). A person
        # then relaxes instead of pushing ever harder: after _HELD_TRY_S it rests (its effort
        # fades), then tries again for _HELD_TRY_S, each try allowed a little more effort than
        # the last (_HELD_ESCALATION over the effort that last moved the pedal, up to
        # _HELD_MAX_FRACTION of its strength) and each rest twice as long (up to
        # _HELD_REST_MAX_S): a robot that now needs more force (a higher F_i) is found out
        # within seconds, a long pause never winds it up to its strength. A pedal that never
        # moved (a map the patient is too weak for) keeps it straining: it cannot tell that
        # from needing more force.
        moving = speed >= _MOVING_MM_S
        resting = False
        hold_ceiling_n = math.inf
        if moving:
            self._engaged = True
            self._held_s = 0.0
            self._hold_tries = 0
            self._hold_resting = False
            self._hold_phase_end_s = _HELD_TRY_S
        elif self._engaged:
            held_s = self._held_s + dt_s
            self._held_s = held_s
            if held_s >= self._hold_phase_end_s:
                if self._hold_resting:
                    self._hold_resting = False
                    self._hold_tries += 1
                    self._hold_phase_end_s = held_s + _HELD_TRY_S
                else:
                    self._hold_resting = True
                    self._hold_phase_end_s = held_s + min(
                        _HELD_REST_S * 2.0**self._hold_tries, _HELD_REST_MAX_S
                    )
            resting = self._hold_resting
            hold_ceiling_n = self._moving_effort_n * _HELD_ESCALATION**self._hold_tries
            hold_ceiling_n = (
                max(
                    min(hold_ceiling_n, _HELD_MAX_FRACTION * profile.strength_n),
                    self._moving_effort_n,
                )
                + _GAIN_EFFORT_N
            )

        fatigue = self._fatigue_rate_per_s
        strength_n = (
            profile.strength_n
            if fatigue == 0.0
            else profile.strength_n * math.exp(fatigue * (t_s - self._task_t0_s))
        )
        # Anti-windup, 2 (diminishing returns): the patient remembers the effort at which the
        # pedal last went clearly faster than at any time in a recent window (a gain).
        # While the pedal follows, pushing beyond that effort (by _GAIN_EFFORT_FRACTION plus
        # _GAIN_EFFORT_N) without a further gain does not pay, so the effort stops there: the
        # speed is then capped by the robot (its speed limit, the reduced speed after a spasm),
        # not by the patient's force, and more force would only strain it.
        ceiling_n = strength_n if hold_ceiling_n > strength_n else hold_ceiling_n
        recent_mm_s = self._recent.update(t_s, speed)
        if speed > recent_mm_s * (1.0 + _GAIN_SPEED_FRACTION) + _GAIN_SPEED_MM_S:
            self._gain_effort_n = self._effort_n
        elif moving and self._engaged:
            gained_n = self._gain_effort_n * (1.0 + _GAIN_EFFORT_FRACTION) + _GAIN_EFFORT_N
            ceiling_n = gained_n if gained_n < ceiling_n else ceiling_n
        error_mm_s = target_mm_s - speed
        proportional_n = profile.speed_kp_n_per_mm_s * error_mm_s
        if resting:
            effort_n = self._effort_n * self._relax_decay
        else:
            integral_n = self._integral_n
            if t_s >= self._hold_until_s:
                integral_n += profile.speed_ki_n_per_mm * error_mm_s * dt_s
            # The integrator never holds more than the effort may reach (classic anti-windup).
            room_n = ceiling_n - proportional_n
            integral_n = room_n if integral_n > room_n else integral_n
            integral_n = integral_n if integral_n > 0.0 else 0.0
            self._integral_n = integral_n
            effort_n = integral_n + proportional_n
            if effort_n < 0.0:
                effort_n = 0.0
            elif effort_n > ceiling_n:
                effort_n = ceiling_n
            if moving:
                self._moving_effort_n = effort_n
        self._effort_n = effort_n
        if dt_s <= 0.0:
            return self._muscle_n
        muscle_n = self._muscle_n + (sign * effort_n - self._muscle_n) * self._muscle_blend
        self._muscle_n = muscle_n

        # What the patient experiences, for the questionnaire.
        self._task_s += dt_s
        self._effort_ns += abs(muscle_n) * dt_s
        if effort_n >= _STRAIN_FRACTION * strength_n:
            self._strain_s += dt_s
        # Progress integrates the perceived motion in the intended direction: a cycle is one
        # turn, or one forward-and-back stroke. The perception delay shifts every cycle
        # boundary equally, so cycle times are unaffected.
        progress_speed = heading * along_speed
        if progress_speed > 0.0:
            self._progress += progress_speed * dt_s / self._cycle_mm
            if self._progress >= 1.0:
                self._complete_cycle(t_s)
        return muscle_n

    def _complete_cycle(self, t_s: float) -> None:
        self._progress -= 1.0
        self._cycles += 1
        cycle_s = t_s - self._cycle_start_s
        self._cycle_start_s = t_s
        if cycle_s > 0.0:
            # Behind the cadence → speed up; ahead → ease off (a square-root step, bounded).
            target_s = 60.0 / self._cadence_cpm
            low, high = _PACE_LIMITS
            self._pace = min(max(self._pace * (cycle_s / target_s) ** _PACE_GAIN, low), high)

    def _schedule_spasm_check(self) -> None:
        t0_s = self._t0_s if self._t0_s is not None else 0.0
        spasms = self.profile.spasms
        next_listed_s = (
            t0_s + spasms[self._spasm_index].at_s if self._spasm_index < len(spasms) else math.inf
        )
        self._spasm_check_s = min(next_listed_s, self._next_random_spasm_s)

    def _spasm_force(self, t_s: float) -> float:
        if t_s >= self._spasm_end_s and not self._start_next_spasm(t_s):
            return 0.0
        shape = min(
            1.0,
            (t_s - self._spasm_start_s) / _SPASM_RAMP_S,
            (self._spasm_end_s - t_s) / _SPASM_RAMP_S,
        )
        return self._spasm_amplitude_n * shape

    def _start_next_spasm(self, t_s: float) -> bool:
        """Begin the spasm due by ``t_s`` if there is one; reschedule the next check."""
        assert self._t0_s is not None
        t0_s = self._t0_s
        spasms = self.profile.spasms
        started = False
        while self._spasm_index < len(spasms) and t0_s + spasms[self._spasm_index].at_s <= t_s:
            spasm = spasms[self._spasm_index]
            self._spasm_index += 1
            end_s = t0_s + spasm.at_s + spasm.duration_s
            if end_s > t_s:
                self._spasm_start_s = t0_s + spasm.at_s
                self._spasm_end_s = end_s
                self._spasm_amplitude_n = spasm.amplitude_n
                started = True
                break
        if not started and t_s >= self._next_random_spasm_s:
            profile = self.profile
            self._spasm_start_s = self._next_random_spasm_s
            self._spasm_end_s = self._spasm_start_s + profile.spasm_duration_s
            self._spasm_amplitude_n = profile.spasm_amplitude_n
            self._next_random_spasm_s = self._spasm_end_s + self._rng.expovariate(
                profile.spasm_rate_per_min / 60.0
            )
            started = True
        self._schedule_spasm_check()
        if started:
            # Keep calling _spasm_force until this spasm is over.
            self._spasm_check_s = min(self._spasm_check_s, self._spasm_start_s)
        return started and self._spasm_start_s <= t_s < self._spasm_end_s

    # -- the questionnaire --------------------------------------------------------------------

    def answer_questionnaire(
        self, session_summary: TaskRecord | None = None
    ) -> QuestionnaireAnswer:
        """Rate the task just done (see the hidden model in the module docstring).

        Args:
            session_summary: the session's record of the task; when given, its cycles and
                duration set the achieved cadence, otherwise the patient's own count does.

        Returns:
            the feeling and its score 1–5, with the hidden reasoning attached.

        Raises:
            PatientError: no task time to rate.
        """
        if self._task_s <= 0.0 or self._cadence_cpm <= 0.0:
            raise PatientError("the patient has no task to rate: run one after start_task")
        profile = self.profile
        effort_n = self._effort_ns / self._task_s
        summary = session_summary
        if summary is not None:
            if not (math.isfinite(summary.duration_s) and summary.duration_s > 0.0):
                raise PatientError(
                    f"session summary duration_s must be > 0, got {summary.duration_s}"
                )
            if summary.cycles < 0:
                raise PatientError(f"session summary cycles must be ≥ 0, got {summary.cycles}")
            achieved = 60.0 * summary.cycles / summary.duration_s
        else:
            achieved = 60.0 * (self._cycles + self._progress) / self._task_s
        shortfall = max(0.0, 1.0 - achieved / self._cadence_cpm)
        strain = self._strain_s / self._task_s
        ratio = max(effort_n, 1e-3) / profile.preferred_effort_n
        noise = self._rng.gauss(0.0, profile.answer_noise) if profile.answer_noise else 0.0
        latent = (
            math.log(ratio) / profile.effort_tolerance
            + _SHORTFALL_WEIGHT * shortfall
            + _STRAIN_WEIGHT * strain
            + noise
        )
        score = 1 + sum(1 for cut in _SCORE_CUTS if latent > cut)
        reasoning = QuestionnaireReasoning(
            effort_n=effort_n,
            effort_ratio=ratio,
            shortfall=shortfall,
            strain=strain,
            achieved_cadence_cpm=achieved,
            target_cadence_cpm=self._cadence_cpm,
            noise=noise,
            latent=latent,
        )
        return QuestionnaireAnswer(feeling=FEELINGS[score - 1], score=score, hidden=reasoning)


def sample_profile(rng: random.Random) -> PatientProfile:
    """A random but plausible patient for synthetic cohorts.

    Strengths, reaction times, tremor, fatigue and — hidden — the preferred effort and its
    tolerance vary between patients, so cohorts differ in how they rate the same parameters.

    Args:
        rng: the cohort's random stream.

    Returns:
        a profile without spasms (add them explicitly for safety tests).
    """
    return PatientProfile(
        strength_n=rng.uniform(80.0, 250.0),
        reaction_delay_s=rng.uniform(0.12, 0.25),
        muscle_time_constant_s=rng.uniform(0.04, 0.08),
        speed_kp_n_per_mm_s=rng.uniform(0.06, 0.14),
        speed_ki_n_per_mm=rng.uniform(0.25, 0.5),
        noise_n=rng.uniform(0.5, 2.5),
        tremor_hz=rng.uniform(6.0, 11.0),
        tremor_n=rng.uniform(0.0, 1.5),
        fatigue_per_min=rng.uniform(0.0, 0.02),
        hip_mm=(0.0, rng.uniform(-1450.0, -1250.0), rng.uniform(420.0, 560.0)),
        preferred_effort_n=rng.uniform(15.0, 45.0),
        effort_tolerance=rng.uniform(0.2, 0.5),
        answer_noise=rng.uniform(0.1, 0.5),
    )
