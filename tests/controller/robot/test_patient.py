from __future__ import annotations

import itertools
import math
import random
import statistics
from dataclasses import dataclass

import pytest

from controller.clock import SimClock
from controller.device import load_default_device
from controller.features import zero_crossings
from controller.fpvc import DEFAULT_PARAMS, PAPER_LITERAL_PARAMS, FPVCParams, desired_velocity
from controller.kalman import ScalarKalman
from controller.kinematics import Vec3, actuator_velocities, forward
from controller.loop import ControlLoop, SessionSummary, StateChanged, run_session
from controller.robot.patient import (
    DEFAULT_CADENCE_CPM,
    FEELINGS,
    PatientError,
    PatientProfile,
    QuestionnaireAnswer,
    Spasm,
    TaskMode,
    TaskOutcome,
    VirtualPatient,
    sample_profile,
)
from controller.robot.sim import SimRobot
from controller.safety import SafetyEvent
from controller.session import SessionSpec
from controller.states import State
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Trajectory

PERIOD_S = 0.002
QUIET = PatientProfile(noise_n=0.0, tremor_n=0.0, answer_noise=0.0)


@dataclass
class Run:
    patient: VirtualPatient
    times_s: list[float]
    force_n: list[float]  # as the patient applied it
    filtered_n: list[float]  # through sensor noise and the Kalman filter
    travelled_mm: list[float]  # cumulative |path motion|
    along_mm: list[float]

    def window(self, start_s: float) -> slice:
        first = next(i for i, t in enumerate(self.times_s) if t >= start_s)
        return slice(first, len(self.times_s))

    def cadence_cpm(self, cycle_mm: float, start_s: float) -> float:
        w = self.window(start_s)
        distance = self.travelled_mm[w][-1] - self.travelled_mm[w][0]
        duration = self.times_s[w][-1] - self.times_s[w][0]
        return 60.0 * distance / cycle_mm / duration

    def mav_n(self, start_s: float) -> float:
        return statistics.fmean(abs(f) for f in self.filtered_n[self.window(start_s)])


def trajectory_for(mode: TaskMode) -> Trajectory:
    return DEFAULT_CIRCLE if mode == "motomed" else DEFAULT_LINE


def cycle_mm(mode: TaskMode) -> float:
    return DEFAULT_CIRCLE.length_mm if mode == "motomed" else 2.0 * DEFAULT_LINE.length_mm


def path_loop(
    mode: TaskMode,
    params: FPVCParams,
    profile: PatientProfile,
    seconds: float,
    seed: int = 0,
    *,
    tau_s: float = 0.05,
) -> Run:
    """The FPVC map closed around the patient on a 1-D model of the pedal along the path: the
    pedal speed follows the planner's tangential speed through a first-order lag τ."""
    trajectory = trajectory_for(mode)
    patient = VirtualPatient(profile, seed=seed)
    patient.start_task(trajectory, mode, "ccw")
    kalman = ScalarKalman()
    sensor = random.Random(seed + 1000)
    blend = 1.0 - math.exp(-PERIOD_S / tau_s)
    s_mm = 0.75 * trajectory.length_mm if mode == "motomed" else 25.0
    v_mm_s = 0.0
    travelled = 0.0
    run = Run(patient, [], [], [], [], [])
    p0 = DEFAULT_LINE.point
    d = DEFAULT_LINE.direction
    for k in range(round(seconds / PERIOD_S)):
        t_s = k * PERIOD_S
        if mode == "motomed":
            point = DEFAULT_CIRCLE.point_at(s_mm / DEFAULT_CIRCLE.length_mm)
        else:
            point = (p0[0] + s_mm * d[0], p0[1] + s_mm * d[1], p0[2] + s_mm * d[2])
        tx, ty, tz = trajectory.tangent(point)
        force = patient.force_n(t_s, point, (v_mm_s * tx, v_mm_s * ty, v_mm_s * tz))
        filtered = kalman.update(force + sensor.gauss(0.0, 0.5))
        target = desired_velocity(point, filtered, trajectory, params, "ccw").v_t_mm_s
        v_mm_s += (target - v_mm_s) * blend
        s_mm += v_mm_s * PERIOD_S
        travelled += abs(v_mm_s) * PERIOD_S
        run.times_s.append(t_s)
        run.force_n.append(force)
        run.filtered_n.append(filtered)
        run.travelled_mm.append(travelled)
        run.along_mm.append(s_mm)
    return run


async def robot_loop(mode: TaskMode, seconds: float, seed: int = 0) -> Run:
    """The whole chain: SimRobot (actuators, sensor, patient) → Kalman → FPVC → inverse
    Jacobian → acceleration-limited command, at 500 Hz."""
    device = load_default_device()
    geometry = device.geometry
    trajectory = trajectory_for(mode)
    clock = [0.0]
    patient = VirtualPatient(PatientProfile(), seed=seed)
    robot = SimRobot(device, lambda: clock[0], patient=patient, seed=seed)
    robot.place(DEFAULT_CIRCLE.point_at(0.75) if mode == "motomed" else DEFAULT_LINE.point_at(0.1))
    patient.start_task(trajectory, mode, "ccw")
    kalman = ScalarKalman()
    params = FPVCParams()
    max_dv = device.limits.max_actuator_accel_mm_s2 * PERIOD_S
    command: Vec3 = (0.0, 0.0, 0.0)
    run = Run(patient, [], [], [], [], [])
    travelled = 0.0
    previous: Vec3 | None = None
    await robot.enable()
    for k in range(round(seconds / PERIOD_S)):
        clock[0] = k * PERIOD_S
        state = await robot.read()
        point = forward(state.lengths_mm, geometry)
        filtered = kalman.update(state.mcf_n)
        desired = desired_velocity(point, filtered, trajectory, params, "ccw")
        wanted = actuator_velocities(point, desired.total_mm_s, geometry)
        command = (
            min(max(wanted[0], command[0] - max_dv), command[0] + max_dv),
            min(max(wanted[1], command[1] - max_dv), command[1] + max_dv),
            min(max(wanted[2], command[2] - max_dv), command[2] + max_dv),
        )
        await robot.command(command)
        if previous is not None:
            tx, ty, tz = trajectory.tangent(point)
            step = (point[0] - previous[0]) * tx + (point[1] - previous[1]) * ty
            travelled += abs(step + (point[2] - previous[2]) * tz)
        previous = point
        run.times_s.append(clock[0])
        run.force_n.append(robot.patient_force_n)
        run.filtered_n.append(filtered)
        run.travelled_mm.append(travelled)
        run.along_mm.append(trajectory.along_mm(point))
    return run


# -- the closed loop ----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["motomed", "cpm"])
async def test_patient_keeps_its_cadence_on_the_simulated_robot(mode: TaskMode) -> None:
    run = await robot_loop(mode, seconds=30.0, seed=2)
    cadence = run.cadence_cpm(cycle_mm(mode), start_s=5.0)
    assert cadence == pytest.approx(DEFAULT_CADENCE_CPM[mode], rel=0.1)
    cycles = cadence * 25.0 / 60.0
    zc = zero_crossings(run.filtered_n[run.window(5.0)])
    assert zc / cycles == pytest.approx(2.0, abs=0.25)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["motomed", "cpm"])
def test_patient_keeps_its_cadence_and_switches_push_pull_twice_a_cycle(mode: TaskMode) -> None:
    run = path_loop(mode, FPVCParams(), PatientProfile(), seconds=60.0, seed=3)
    cadence = run.cadence_cpm(cycle_mm(mode), start_s=5.0)
    assert cadence == pytest.approx(DEFAULT_CADENCE_CPM[mode], rel=0.08)
    cycles = cadence * 55.0 / 60.0
    assert zero_crossings(run.filtered_n[run.window(5.0)]) / cycles == pytest.approx(2.0, abs=0.2)


def test_motomed_pushes_on_the_extension_half_and_pulls_on_the_flexion_half() -> None:
    run = path_loop("motomed", FPVCParams(), QUIET, seconds=30.0)
    hip = QUIET.hip_mm
    agree = total = 0
    for t, force, s_mm in zip(run.times_s, run.force_n, run.along_mm, strict=True):
        if t < 5.0 or abs(force) < 10.0:
            continue
        point = DEFAULT_CIRCLE.point_at(s_mm / DEFAULT_CIRCLE.length_mm)
        tangent = DEFAULT_CIRCLE.tangent(point)
        away = sum(tangent[i] * (point[i] - hip[i]) for i in range(3))
        total += 1
        agree += (force > 0.0) == (away > 0.0)
    # The patient acts on what it perceived a reaction time ago: it lags the geometry a little.
    assert agree / total > 0.85


def test_cpm_pushes_forward_pulls_back_and_turns_at_the_segment_ends() -> None:
    run = path_loop("cpm", FPVCParams(), QUIET, seconds=30.0)
    along = run.along_mm[run.window(2.0)]
    assert min(along) > -5.0
    assert max(along) < DEFAULT_LINE.length_mm + 5.0
    assert min(along) < 15.0
    assert max(along) > DEFAULT_LINE.length_mm - 15.0
    w = run.window(2.0)
    forward_force = [
        f for f, a, b in zip(run.force_n[w], along, along[1:], strict=False) if b - a > 0.05
    ]
    backward_force = [
        f for f, a, b in zip(run.force_n[w], along, along[1:], strict=False) if b - a < -0.05
    ]
    assert statistics.fmean(forward_force) > 10.0
    assert statistics.fmean(backward_force) < -10.0


TREND_SECONDS = 20.0


def test_effort_rises_with_the_initial_threshold_quick() -> None:
    low = path_loop("motomed", FPVCParams(f_i_n=5.0), QUIET, seconds=8.0).mav_n(start_s=4.0)
    high = path_loop("motomed", FPVCParams(f_i_n=25.0), QUIET, seconds=8.0).mav_n(start_s=4.0)
    assert high - low > 10.0


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["motomed", "cpm"])
@pytest.mark.parametrize(
    ("field", "values"),
    [
        ("f_i_n", (5.0, 15.0, 25.0)),  # F_i rises → more effort
        ("k_l_mm_per_n_s", (10.0, 7.5, 5.0)),  # k_l falls → more effort
        ("v_lm_mm_s", (110.0, 70.0, 30.0)),  # V_lm falls → more effort
    ],
)
def test_effort_rises_as_the_fpvc_map_gets_stiffer(
    mode: TaskMode, field: str, values: tuple[float, float, float]
) -> None:
    efforts = []
    for value in values:
        params = FPVCParams(**{field: value})
        run = path_loop(mode, params, PatientProfile(), seconds=TREND_SECONDS, seed=4)
        efforts.append(run.mav_n(start_s=5.0))
        # The patient still keeps roughly its cadence: it pays with effort, not with speed.
        cadence = run.cadence_cpm(cycle_mm(mode), start_s=5.0)
        assert cadence == pytest.approx(DEFAULT_CADENCE_CPM[mode], rel=0.12)
    assert efforts[0] < efforts[1] < efforts[2]
    assert efforts[2] - efforts[0] > 5.0


@pytest.mark.slow
def test_questionnaire_moves_from_boredom_to_frustration_as_effort_rises() -> None:
    answers = []
    for f_i_n in (0.0, 10.0, 25.0, 45.0):
        run = path_loop("motomed", FPVCParams(f_i_n=f_i_n), QUIET, seconds=20.0)
        answers.append(run.patient.answer_questionnaire())
    scores = [answer.score for answer in answers]
    assert scores == sorted(scores)
    assert scores[0] <= 2 and answers[0].feeling in ("boredom", "relaxation")
    assert scores[-1] >= 4 and answers[-1].feeling in ("stress", "frustration")
    efforts = [answer.hidden.effort_n for answer in answers]
    assert efforts == sorted(efforts)
    assert all(answer.feeling == FEELINGS[answer.score - 1] for answer in answers)


def test_a_patient_too_weak_for_the_map_strains_tires_and_is_frustrated() -> None:
    weak = PatientProfile(
        strength_n=30.0, fatigue_per_min=0.3, noise_n=0.0, tremor_n=0.0, answer_noise=0.0
    )
    run = path_loop("motomed", FPVCParams(f_i_n=45.0), weak, seconds=60.0)
    assert run.travelled_mm[-1] == 0.0  # 30 N never passes F_i = 45 N
    early = statistics.fmean(abs(f) for f in run.force_n[run.window(2.0)][:1000])
    late = statistics.fmean(abs(f) for f in run.force_n[run.window(58.0)])
    assert early == pytest.approx(30.0 * 0.7 ** (3.0 / 60.0), rel=0.01)
    assert late == pytest.approx(30.0 * 0.7 ** (59.0 / 60.0), rel=0.01)
    answer = run.patient.answer_questionnaire()
    assert answer.score == 5
    assert answer.hidden.strain > 0.9
    assert answer.hidden.shortfall == pytest.approx(1.0)


# -- the patient's own dynamics -----------------------------------------------------------------


def _first_sign_change_s(run: Run, after_s: float) -> float:
    w = run.window(after_s)
    times = run.times_s[w]
    forces = run.force_n[w]
    for i in range(1, len(forces)):
        if forces[i - 1] > 0.0 >= forces[i] or forces[i - 1] < 0.0 <= forces[i]:
            return times[i]
    raise AssertionError("no sign change")


def test_reaction_delay_postpones_the_push_pull_switch() -> None:
    """Open loop: the pedal goes round at a fixed speed; only the perception delay differs."""

    def switch_time(delay_s: float) -> float:
        patient = VirtualPatient(
            PatientProfile(noise_n=0.0, tremor_n=0.0, reaction_delay_s=delay_s), seed=1
        )
        patient.start_task(DEFAULT_CIRCLE, "motomed", "ccw")
        run = Run(patient, [], [], [], [], [])
        speed = 60.0
        for k in range(round(6.0 / PERIOD_S)):
            t = k * PERIOD_S
            s = 0.6 * DEFAULT_CIRCLE.length_mm + speed * t
            point = DEFAULT_CIRCLE.point_at(s / DEFAULT_CIRCLE.length_mm)
            tx, ty, tz = DEFAULT_CIRCLE.tangent(point)
            run.times_s.append(t)
            run.force_n.append(patient.force_n(t, point, (speed * tx, speed * ty, speed * tz)))
        return _first_sign_change_s(run, after_s=0.5)

    assert switch_time(0.3) - switch_time(0.1) == pytest.approx(0.2, abs=0.006)


def test_listed_spasm_is_a_plateau_above_threshold_for_its_duration() -> None:
    profile = PatientProfile(spasms=(Spasm(at_s=6.0, amplitude_n=200.0, duration_s=0.5),))
    run = path_loop("motomed", FPVCParams(), profile, seconds=8.0)
    above = [t for t, f in zip(run.times_s, run.force_n, strict=True) if f > 150.0]
    assert above
    assert min(above) == pytest.approx(6.0, abs=0.03)
    assert max(above) - min(above) >= 0.4
    assert max(above) <= 6.5
    assert max(abs(f) for f in run.force_n[run.window(6.6)]) < 100.0


@pytest.mark.slow
def test_random_spasms_arrive_at_their_rate() -> None:
    profile = PatientProfile(spasm_rate_per_min=20.0, spasm_amplitude_n=180.0)
    run = path_loop("motomed", FPVCParams(), profile, seconds=90.0, seed=5)
    onsets = sum(1 for a, b in itertools.pairwise(run.force_n) if a <= 120.0 < b)
    # Poisson with mean 30 over 90 s (minus the spasms' own duration): within ±3σ.
    assert 12 <= onsets <= 45


def test_force_at_rest_is_noise_and_tremor_only() -> None:
    profile = PatientProfile(noise_n=1.5, tremor_n=0.0)
    patient = VirtualPatient(profile, seed=9)
    point = DEFAULT_CIRCLE.point_at(0.5)
    forces = [patient.force_n(k * PERIOD_S, point, (0.0, 0.0, 0.0)) for k in range(60_000)]
    # Ornstein–Uhlenbeck with τ = 0.1 s over 120 s: ~600 independent stretches.
    assert statistics.fmean(forces) == pytest.approx(0.0, abs=0.3)
    assert statistics.pstdev(forces) == pytest.approx(1.5, rel=0.12)

    tremor = VirtualPatient(PatientProfile(noise_n=0.0, tremor_n=2.0, tremor_hz=9.0), seed=9)
    shaking = [tremor.force_n(k * 0.0005, point, (0.0, 0.0, 0.0)) for k in range(20_000)]
    crossings = sum(1 for a, b in itertools.pairwise(shaking) if a * b < 0.0)
    assert crossings == pytest.approx(2 * 9.0 * 10.0, abs=2)
    assert max(shaking) == pytest.approx(2.0, abs=0.01)


def test_same_seed_same_forces_other_seed_other_forces() -> None:
    first = path_loop("cpm", FPVCParams(), PatientProfile(), seconds=5.0, seed=11)
    again = path_loop("cpm", FPVCParams(), PatientProfile(), seconds=5.0, seed=11)
    other = path_loop("cpm", FPVCParams(), PatientProfile(), seconds=5.0, seed=12)
    assert first.force_n == again.force_n
    assert first.force_n != other.force_n


def test_repeated_time_returns_the_same_force() -> None:
    patient = VirtualPatient(seed=1)
    patient.start_task(DEFAULT_CIRCLE, "motomed", "ccw")
    point = DEFAULT_CIRCLE.point_at(0.75)
    patient.force_n(0.0, point, (0.0, 0.0, 0.0))
    value = patient.force_n(0.5, point, (0.0, 0.0, 0.0))
    assert patient.force_n(0.5, point, (0.0, 50.0, 0.0)) == value
    assert patient.force_n(0.4, point, (0.0, 50.0, 0.0)) == value


# -- the questionnaire --------------------------------------------------------------------------


def test_answer_keeps_its_reasoning_private() -> None:
    run = path_loop("motomed", FPVCParams(), PatientProfile(), seconds=5.0)
    answer = run.patient.answer_questionnaire()
    assert "hidden" not in repr(answer)
    assert "latent" not in repr(answer)
    twin = QuestionnaireAnswer(
        answer.feeling,
        answer.score,
        hidden=answer.hidden.__class__(
            **{**answer.hidden.__dict__, "latent": answer.hidden.latent + 9.0}
        ),
    )
    assert twin == answer


def test_outcome_with_missed_cycles_raises_the_score() -> None:
    run = path_loop("motomed", FPVCParams(), QUIET, seconds=20.0)
    own = run.patient.answer_questionnaire()
    missed = run.patient.answer_questionnaire(TaskOutcome(duration_s=20.0, cycles=0))
    assert missed.hidden.shortfall == pytest.approx(1.0)
    assert missed.hidden.latent == pytest.approx(
        own.hidden.latent + 3.0 * (1 - own.hidden.shortfall)
    )
    assert missed.score >= own.score
    with pytest.raises(PatientError, match="duration_s"):
        run.patient.answer_questionnaire(TaskOutcome(duration_s=0.0, cycles=3))


def test_no_task_no_answer() -> None:
    with pytest.raises(PatientError, match="no task"):
        VirtualPatient().answer_questionnaire()


@pytest.mark.slow
def test_sampled_cohort_varies_and_rates_the_same_task_differently() -> None:
    rng = random.Random(21)
    profiles = [sample_profile(rng) for _ in range(10)]
    again = [sample_profile(random.Random(21)) for _ in range(1)]
    assert again[0] == profiles[0]
    strengths = [p.strength_n for p in profiles]
    preferences = [p.preferred_effort_n for p in profiles]
    assert max(strengths) - min(strengths) > 50.0
    assert max(preferences) - min(preferences) > 10.0
    scores = {
        path_loop("motomed", FPVCParams(), profile, seconds=12.0, seed=i)
        .patient.answer_questionnaire()
        .score
        for i, profile in enumerate(profiles)
    }
    assert len(scores) >= 3


# -- validation ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("strength_n", 0.0),
        ("reaction_delay_s", -0.1),
        ("fatigue_per_min", 1.0),
        ("cadence_cpm", 0.0),
        ("noise_n", math.nan),
        ("preferred_effort_n", -5.0),
        ("tremor_hz", True),
    ],
)
def test_profile_names_a_bad_field(field: str, value: float) -> None:
    with pytest.raises(PatientError, match=field):
        PatientProfile(**{field: value})  # type: ignore[arg-type]


def test_spasm_and_task_are_checked() -> None:
    with pytest.raises(PatientError, match="duration_s"):
        Spasm(at_s=1.0, amplitude_n=100.0, duration_s=0.01)
    with pytest.raises(PatientError, match="at_s"):
        Spasm(at_s=-1.0, amplitude_n=100.0)
    patient = VirtualPatient()
    with pytest.raises(PatientError, match="needs a line"):
        patient.start_task(DEFAULT_CIRCLE, "cpm")
    with pytest.raises(PatientError, match="needs a circle"):
        patient.start_task(DEFAULT_LINE, "motomed")
    with pytest.raises(PatientError, match="direction"):
        patient.start_task(DEFAULT_CIRCLE, "motomed", "up")  # type: ignore[arg-type]
    with pytest.raises(PatientError, match="cadence"):
        patient.start_task(DEFAULT_CIRCLE, "motomed", cadence_cpm=-1.0)
    patient.start_task(DEFAULT_LINE, "cpm", cadence_cpm=12.0)
    assert patient.target_speed_mm_s == pytest.approx(12.0 * 2 * DEFAULT_LINE.length_mm / 60.0)


def test_a_pedal_on_the_circle_axis_gets_no_voluntary_force_instead_of_an_error() -> None:
    patient = VirtualPatient(PatientProfile(noise_n=0.0, tremor_n=0.0), seed=1)
    patient.start_task(DEFAULT_CIRCLE, "motomed", "ccw")
    centre = DEFAULT_CIRCLE.center
    forces = [patient.force_n(0.002 * k, centre, (0.0, 0.0, 0.0)) for k in range(200)]
    assert all(math.isfinite(f) for f in forces)
    assert max(abs(f) for f in forces) == 0.0


# -- anti-windup: a held pedal, a capped speed, a spasm pause in the control loop ----------------


def constrained_loop(
    profile: PatientProfile,
    seconds: float,
    *,
    hold: tuple[float, float] = (math.inf, math.inf),
    cap_mm_s: float = math.inf,
    params_after: tuple[float, FPVCParams] | None = None,
) -> Run:
    """``path_loop`` on the circle, with the robot holding the pedal still for ``hold`` (s, from
    and to), capping its speed at ``cap_mm_s``, or switching the map at a time."""
    patient = VirtualPatient(profile, seed=0)
    patient.start_task(DEFAULT_CIRCLE, "motomed", "ccw")
    kalman = ScalarKalman()
    sensor = random.Random(1000)
    blend = 1.0 - math.exp(-PERIOD_S / 0.05)
    s_mm = 0.75 * DEFAULT_CIRCLE.length_mm
    v_mm_s = 0.0
    travelled = 0.0
    params = FPVCParams()
    run = Run(patient, [], [], [], [], [])
    for k in range(round(seconds / PERIOD_S)):
        t_s = k * PERIOD_S
        if params_after is not None and t_s >= params_after[0]:
            params = params_after[1]
        point = DEFAULT_CIRCLE.point_at(s_mm / DEFAULT_CIRCLE.length_mm)
        tx, ty, tz = DEFAULT_CIRCLE.tangent(point)
        force = patient.force_n(t_s, point, (v_mm_s * tx, v_mm_s * ty, v_mm_s * tz))
        filtered = kalman.update(force + sensor.gauss(0.0, 0.5))
        target = min(desired_velocity(point, filtered, DEFAULT_CIRCLE, params).v_t_mm_s, cap_mm_s)
        v_mm_s = 0.0 if hold[0] <= t_s < hold[1] else v_mm_s + (target - v_mm_s) * blend
        s_mm += v_mm_s * PERIOD_S
        travelled += abs(v_mm_s) * PERIOD_S
        run.times_s.append(t_s)
        run.force_n.append(force)
        run.filtered_n.append(filtered)
        run.travelled_mm.append(travelled)
        run.along_mm.append(s_mm)
    return run


def _between(run: Run, values: list[float], start_s: float, end_s: float) -> list[float]:
    return [v for t, v in zip(run.times_s, values, strict=True) if start_s <= t < end_s]


def test_a_held_pedal_makes_the_patient_rest_and_try_again_without_winding_up() -> None:
    run = constrained_loop(QUIET, 24.0, hold=(6.0, 16.0))
    before = statistics.fmean(abs(f) for f in _between(run, run.force_n, 4.0, 6.0))
    held = [abs(f) for f in _between(run, run.force_n, 6.0, 16.0)]
    assert 15.0 < before < 35.0
    # Pushing on against a still pedal for 10 s used to wind the effort up to the strength;
    # now it stays well below it, and below the 120 N spasm threshold of a session.
    assert max(held) < 100.0 < QUIET.strength_n
    magnitude = [abs(f) for f in run.force_n]
    assert min(_between(run, magnitude, 7.0, 9.0)) < 1.0  # it rests …
    first_try = max(_between(run, magnitude, 6.0, 7.0))
    assert max(_between(run, magnitude, 12.0, 16.0)) > 1.5 * first_try  # … and tries harder
    # Released, it gets the pedal going again with an ordinary effort.
    moved = run.travelled_mm
    assert moved[-1] - _between(run, moved, 20.0, 24.0)[0] > 200.0
    assert max(_between(run, magnitude, 18.0, 24.0)) < 2.5 * before


def test_a_pedal_that_needs_more_force_after_a_hold_is_still_found_out() -> None:
    # The therapist raises F_i to 45 N while the pedal is held: the patient's tries grow.
    run = constrained_loop(QUIET, 30.0, hold=(6.0, 8.0), params_after=(6.0, FPVCParams(f_i_n=45.0)))
    moved = run.travelled_mm
    assert moved[-1] - _between(run, moved, 25.0, 30.0)[0] > 300.0
    assert max(abs(f) for f in _between(run, run.force_n, 25.0, 30.0)) > 45.0


def test_a_speed_cap_below_the_cadence_does_not_wind_the_effort_up() -> None:
    # The robot goes no faster than 40 mm/s (say, the reduced speed after a spasm): pushing
    # harder gains nothing, so the patient does not strain toward its strength.
    run = constrained_loop(QUIET, 30.0, cap_mm_s=40.0)
    late = [abs(f) for f in _between(run, run.force_n, 10.0, 30.0)]
    assert max(late) < 0.4 * QUIET.strength_n
    assert run.cadence_cpm(DEFAULT_CIRCLE.length_mm, start_s=10.0) == pytest.approx(
        60.0 * 40.0 / DEFAULT_CIRCLE.length_mm, rel=0.1
    )
    assert run.patient.answer_questionnaire().hidden.strain == 0.0


async def spasm_session(
    params: FPVCParams, profile: PatientProfile
) -> tuple[SessionSummary, list[SafetyEvent], list[StateChanged]]:
    """A 20-s MOTomed session through the control loop on the simulated robot."""
    device = load_default_device()
    clock = SimClock()
    patient = VirtualPatient(profile, seed=3)
    robot = SimRobot(device, clock.now, patient=patient, seed=3)
    robot.place(DEFAULT_CIRCLE.point_at(0.0))
    # The patient pedals from the first tick: no approach (which it would strain against).
    loop = ControlLoop(robot, device, clock, approach=False)
    await loop.run(until=lambda: loop.state is State.READY, max_ticks=1000)
    spec = SessionSpec(session_id="s", mode="motomed", duration_s=20.0, params=params)
    patient.start_task(spec.trajectory.build(), "motomed", "ccw")
    summary = await run_session(loop, spec, max_s=60.0)
    events = loop.events.drain()
    return (
        summary,
        [e for e in events if isinstance(e, SafetyEvent)],
        [e for e in events if isinstance(e, StateChanged)],
    )


def _resumes(changes: list[StateChanged]) -> list[StateChanged]:
    return [c for c in changes if c.reason.startswith("spasm pause over")]


async def test_a_default_patient_resumes_after_a_spasm_pause_and_carries_on() -> None:
    # Held through the 3 s pause, the patient used to wind its push up past the 120 N spasm
    # threshold, so the session paused again right after resuming (and again …).
    profile = PatientProfile(spasms=(Spasm(at_s=5.0, amplitude_n=180.0, duration_s=0.5),))
    summary, safety, changes = await spasm_session(DEFAULT_PARAMS, profile)
    assert [e.kind for e in safety] == ["spasm"]
    assert len(_resumes(changes)) == 1
    assert summary.reason == "program complete" and summary.spasms == 1
    assert summary.cycles >= 2


async def test_a_paper_literal_session_resumes_after_each_spasm_pause() -> None:
    # With the printed values the patient strains past the threshold by itself (≈ 25 mm/s at
    # full strength, far below its cadence). Held, it relaxes, so every pause ends; it strains
    # again after each, and the spasm streak ends the session in a safe stop.
    summary, safety, changes = await spasm_session(PAPER_LITERAL_PARAMS, PatientProfile())
    spasms = [e for e in safety if e.kind == "spasm"]
    assert len(spasms) >= 2
    assert len(_resumes(changes)) == len(spasms)
    assert summary.final_state is State.STOPPED
    assert summary.reason in ("program complete", "safe stop: spasm_limit")
