from __future__ import annotations

import inspect
import itertools
import math
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.device import DeviceConfig, load_default_device
from controller.kinematics import KinematicsError, Vec3, forward, inverse
from controller.robot.base import (
    ROBOT_FLAGS_MASK,
    CommandRejected,
    CommTimeout,
    DriveFault,
    Robot,
    RobotFlags,
    RobotState,
)
from controller.robot.patient import VirtualPatient
from controller.robot.sim import (
    FAULT_TYPES,
    ActuatorRunaway,
    ActuatorStall,
    CommLoss,
    DriveTrip,
    ForceDropout,
    ForceFrozen,
    ForceNaN,
    ForceSpike,
    PositionNaN,
    SimConfig,
    SimRobot,
    StrokeOverrun,
)
from controller.trajectory import DEFAULT_CIRCLE

DEVICE = load_default_device()
GEOMETRY = DEVICE.geometry
LIMITS = DEVICE.limits
PERIOD_S = 0.002


class ManualClock:
    """A clock the test moves by hand, in whole ticks (t = k·T) as the loop does."""

    def __init__(self, period_s: float = PERIOD_S) -> None:
        self.period_s = period_s
        self.tick = 0

    def now(self) -> float:
        return self.tick * self.period_s

    def step(self, ticks: int = 1) -> None:
        self.tick += ticks


def make(
    config: SimConfig | None = None,
    patient: VirtualPatient | None = None,
    seed: int = 0,
    device: DeviceConfig = DEVICE,
) -> tuple[SimRobot, ManualClock]:
    clock = ManualClock()
    return SimRobot(device, clock.now, patient=patient, config=config, seed=seed), clock


QUIET = SimConfig(force_noise_n=0.0)


async def run(robot: SimRobot, clock: ManualClock, seconds: float) -> RobotState:
    state = await robot.read()
    for _ in range(round(seconds / clock.period_s)):
        clock.step()
        state = await robot.read()
    return state


def test_sim_robot_has_every_protocol_method_as_a_coroutine() -> None:
    robot, _ = make()
    as_protocol: Robot = robot  # checked statically by mypy, at run time below
    for name in ("read", "command", "enable", "disable", "estop"):
        assert inspect.iscoroutinefunction(getattr(as_protocol, name)), name
    assert all(flag.value <= ROBOT_FLAGS_MASK for flag in RobotFlags)


async def test_starts_disabled_at_rest_at_home_and_flags_a_simulation() -> None:
    robot, _ = make(QUIET)
    state = await robot.read()
    home_lengths = inverse(SimConfig().home_mm, GEOMETRY)
    for measured, expected in zip(state.lengths_mm, home_lengths, strict=True):
        assert measured == pytest.approx(expected, abs=0.005 + 1e-9)
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    assert RobotFlags.SIMULATED in state.flags
    assert RobotFlags.BRAKE_ENGAGED in state.flags
    assert RobotFlags.ENABLED not in state.flags
    assert state.timestamp_s == state.force_timestamp_s == 0.0


async def test_velocity_step_response_is_a_first_order_lag() -> None:
    # 20 mm/s over τ = 50 ms needs 400 mm/s² at first, below the 1000 mm/s² limit: pure lag.
    config = SimConfig(force_noise_n=0.0, velocity_time_constant_s=0.05)
    robot, clock = make(config)
    await robot.enable()
    x0 = (await robot.read()).lengths_mm[0]
    x0_true = robot.true_lengths_mm[0]
    u = 20.0
    tau = config.velocity_time_constant_s
    await robot.command((u, 0.0, 0.0))
    for tick in range(1, 201):
        clock.step()
        state = await robot.read()
        t = tick * PERIOD_S
        expected_v = u * (1.0 - math.exp(-t / tau))
        expected_x = x0_true + u * (t - tau * (1.0 - math.exp(-t / tau)))
        # Readings are quantised: half a quantum, plus the trapezoid's tiny error.
        assert state.velocities_mm_s[0] == pytest.approx(expected_v, abs=0.05 + 1e-9)
        assert robot.true_velocities_mm_s[0] == pytest.approx(expected_v, rel=1e-9, abs=1e-9)
        assert state.lengths_mm[0] == pytest.approx(expected_x, abs=0.005 + 1e-4)
        assert state.lengths_mm[1:] == (await robot.read()).lengths_mm[1:]
    assert state.lengths_mm[0] > x0


async def test_acceleration_limit_shapes_a_large_step() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((150.0, 0.0, 0.0))
    clock.step(10)  # 20 ms at ≤ 1000 mm/s² is ≤ 20 mm/s; the lag alone would give 49 mm/s
    await robot.read()
    assert robot.true_velocities_mm_s[0] == pytest.approx(
        LIMITS.max_actuator_accel_mm_s2 * 0.02, rel=1e-9
    )


command_sequences = st.lists(
    st.tuples(
        st.floats(-400.0, 400.0),
        st.floats(-400.0, 400.0),
        st.floats(-400.0, 400.0),
        st.integers(1, 400),  # hold, ticks of 2 ms
    ),
    min_size=1,
    max_size=8,
)


@settings(max_examples=25, deadline=None)
@given(command_sequences)
async def test_speed_acceleration_and_stroke_limits_are_never_exceeded(
    sequence: list[tuple[float, float, float, int]],
) -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    max_speed = LIMITS.max_actuator_speed_mm_s
    max_dv = LIMITS.max_actuator_accel_mm_s2 * PERIOD_S
    previous = robot.true_velocities_mm_s
    for v1, v2, v3, hold in sequence:
        await robot.command((v1, v2, v3))
        for _ in range(hold):
            clock.step()
            state = await robot.read()
            velocities = robot.true_velocities_mm_s
            for i in range(3):
                assert abs(velocities[i]) <= max_speed + 1e-9
                # Hitting an end stop zeroes the velocity at once (a hard stop); a tick in which
                # the actuator may have touched one is exempt from the acceleration limit.
                reach_mm = max_speed * PERIOD_S
                if (
                    GEOMETRY.stroke_min_mm + reach_mm
                    < robot.true_lengths_mm[i]
                    < GEOMETRY.stroke_max_mm - reach_mm
                ):
                    assert abs(velocities[i] - previous[i]) <= max_dv + 1e-9
                assert GEOMETRY.stroke_min_mm <= robot.true_lengths_mm[i]
                assert robot.true_lengths_mm[i] <= GEOMETRY.stroke_max_mm
                assert GEOMETRY.stroke_min_mm - 0.005 <= state.lengths_mm[i]
                assert state.lengths_mm[i] <= GEOMETRY.stroke_max_mm + 0.005
            previous = velocities


async def test_hard_stop_at_the_stroke_end_sets_the_flag() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((0.0, 0.0, 150.0))
    state = await run(robot, clock, 3.0)  # 210 mm of stroke takes < 2 s at 150 mm/s
    assert robot.true_lengths_mm[2] == GEOMETRY.stroke_max_mm
    assert state.velocities_mm_s[2] == 0.0
    assert RobotFlags.STROKE_LIMIT in state.flags
    await robot.command((0.0, 0.0, -50.0))
    state = await run(robot, clock, 0.2)
    assert robot.true_lengths_mm[2] < GEOMETRY.stroke_max_mm
    assert RobotFlags.STROKE_LIMIT not in state.flags


async def test_commands_above_the_drive_limit_are_clipped() -> None:
    robot, clock = make(SimConfig(force_noise_n=0.0, max_speed_mm_s=60.0))
    await robot.enable()
    await robot.command((-1000.0, 0.0, 0.0))
    await run(robot, clock, 0.8)
    # The set-point is clipped to the limit, and the lag approaches it from inside.
    assert robot.true_velocities_mm_s[0] == pytest.approx(-60.0, abs=0.01)
    assert robot.true_velocities_mm_s[0] >= -60.0


async def test_disable_is_a_controlled_stop_then_the_brake() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((40.0, 0.0, 0.0))
    await run(robot, clock, 0.5)
    await robot.disable()
    await robot.command((40.0, 0.0, 0.0))  # ignored while disabled
    clock.step(5)
    state = await robot.read()
    assert 0.0 < state.velocities_mm_s[0] < 40.0
    assert RobotFlags.BRAKE_ENGAGED not in state.flags
    state = await run(robot, clock, 1.0)
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    assert RobotFlags.BRAKE_ENGAGED in state.flags
    assert RobotFlags.ENABLED not in state.flags


async def test_estop_latches_brakes_at_the_acceleration_limit_and_enable_clears_it() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((60.0, -60.0, 0.0))
    await run(robot, clock, 0.5)
    v1, v2, _ = robot.true_velocities_mm_s
    assert (v1, v2) == pytest.approx((60.0, -60.0), abs=0.05)
    await robot.estop()
    await robot.command((60.0, -60.0, 0.0))  # ignored
    clock.step(25)  # 50 ms at 1000 mm/s² removes 50 mm/s
    state = await robot.read()
    assert robot.true_velocities_mm_s[0] == pytest.approx(v1 - 50.0, abs=1e-9)
    assert robot.true_velocities_mm_s[1] == pytest.approx(v2 + 50.0, abs=1e-9)
    assert RobotFlags.ESTOP_INPUT in state.flags
    state = await run(robot, clock, 0.2)
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    assert RobotFlags.ESTOP_INPUT in state.flags
    assert RobotFlags.BRAKE_ENGAGED in state.flags
    before = state.lengths_mm
    await robot.enable()
    state = await run(robot, clock, 0.2)
    assert RobotFlags.ESTOP_INPUT not in state.flags
    assert RobotFlags.ENABLED in state.flags
    assert state.lengths_mm == before  # the reset does not move the robot


async def test_non_finite_command_is_rejected_and_brakes() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((30.0, 0.0, 0.0))
    await run(robot, clock, 0.3)
    with pytest.raises(CommandRejected, match="non-finite"):
        await robot.command((math.nan, 0.0, 0.0))
    state = await run(robot, clock, 1.0)
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)


async def test_force_sensor_noise_statistics_and_offset() -> None:
    config = SimConfig(force_noise_n=0.8, force_offset_n=1.5)
    robot, clock = make(config, seed=3)
    readings = []
    for _ in range(4000):
        clock.step()
        readings.append((await robot.read()).mcf_n)
    mean = statistics.fmean(readings)
    sd = statistics.stdev(readings)
    assert mean == pytest.approx(1.5, abs=4 * 0.8 / math.sqrt(4000))
    assert sd == pytest.approx(0.8, rel=0.06)
    # Independent samples: the lag-1 autocorrelation is near zero.
    centred = [r - mean for r in readings]
    lag1 = sum(a * b for a, b in itertools.pairwise(centred)) / sum(c * c for c in centred)
    assert abs(lag1) < 0.05


@pytest.mark.parametrize(
    ("applied_n", "expected_n", "saturated"),
    [(400.0, 300.0, True), (-1000.0, -300.0, True), (299.0, 299.0, False), (-120.0, -120.0, False)],
)
async def test_force_saturates_at_the_sensor_range(
    applied_n: float, expected_n: float, saturated: bool
) -> None:
    robot, clock = make(QUIET)
    robot.external_force_n = applied_n
    clock.step()
    state = await robot.read()
    assert state.mcf_n == pytest.approx(expected_n)
    assert (RobotFlags.FORCE_SATURATED in state.flags) is saturated


async def _trace(robot: SimRobot, clock: ManualClock, ticks: int) -> list[RobotState]:
    await robot.enable()
    states = []
    for tick in range(ticks):
        if tick % 50 == 0:
            phase = tick / 50
            await robot.command((20.0 * math.sin(phase), 10.0 * math.cos(phase), -15.0))
        clock.step()
        states.append(await robot.read())
    return states


async def test_deterministic_for_a_seed() -> None:
    def build(seed: int) -> tuple[SimRobot, ManualClock]:
        patient = VirtualPatient(seed=seed)
        patient.start_task(DEFAULT_CIRCLE, "motomed", "ccw")
        return make(patient=patient, seed=seed)

    first = await _trace(*build(7), 1000)
    second = await _trace(*build(7), 1000)
    other = await _trace(*build(8), 1000)
    assert first == second
    assert [s.mcf_n for s in first] != [s.mcf_n for s in other]
    assert [s.lengths_mm for s in first] == [s.lengths_mm for s in other]


async def test_reads_in_between_do_not_change_the_physics() -> None:
    # The physics runs on its own substep grid: reading more often gives the same motion.
    fast, fast_clock = make(QUIET)
    slow, slow_clock = make(QUIET)
    for robot in (fast, slow):
        await robot.enable()
        await robot.command((35.0, -12.0, 8.0))
    for _ in range(500):
        fast_clock.step()
        await fast.read()
    slow_clock.step(500)
    await slow.read()
    assert fast.true_lengths_mm == slow.true_lengths_mm
    assert fast.true_velocities_mm_s == slow.true_velocities_mm_s


async def test_long_idle_stretch_is_skipped_without_changing_the_state() -> None:
    robot, clock = make(QUIET)
    before = await robot.read()
    clock.step(round(3600 / PERIOD_S))  # an hour at rest
    state = await robot.read()
    assert state.lengths_mm == before.lengths_mm
    assert state.timestamp_s == pytest.approx(3600.0)


def test_place_puts_the_pedal_at_a_point_at_rest() -> None:
    robot, _ = make(QUIET)
    point: Vec3 = DEFAULT_CIRCLE.point_at(0.3)
    robot.place(point)
    assert robot.true_lengths_mm == inverse(point, GEOMETRY)
    assert forward(robot.true_lengths_mm, GEOMETRY) == pytest.approx(point, abs=1e-9)
    assert robot.true_velocities_mm_s == (0.0, 0.0, 0.0)
    with pytest.raises(KinematicsError):
        robot.place((0.0, -3000.0, 0.0))


class RecordingPatient:
    """Stands in for a VirtualPatient: records what it feels, pushes a constant force."""

    def __init__(self, force_n: float) -> None:
        self.force = force_n
        self.calls: list[tuple[float, Vec3, Vec3]] = []

    def force_n(self, t_s: float, pedal_mm: Vec3, pedal_velocity_mm_s: Vec3) -> float:
        self.calls.append((t_s, pedal_mm, pedal_velocity_mm_s))
        return self.force


async def test_patient_feels_the_pedal_and_its_force_reaches_the_sensor() -> None:
    recorder = RecordingPatient(42.0)
    robot, clock = make(QUIET, patient=recorder)  # type: ignore[arg-type]
    robot.external_force_n = -2.0
    await robot.enable()
    await robot.command((30.0, 5.0, -20.0))
    state = await run(robot, clock, 0.5)
    assert state.mcf_n == pytest.approx(40.0)
    times = [call[0] for call in recorder.calls]
    period = SimConfig().patient_period_s
    assert all(b - a == pytest.approx(period) for a, b in itertools.pairwise(times))
    t_last, pedal_last, velocity_last = recorder.calls[-1]
    assert pedal_last == pytest.approx(forward(robot.true_lengths_mm, GEOMETRY), abs=1e-9)
    t_prev, pedal_prev, _ = recorder.calls[-2]
    for i in range(3):
        assert velocity_last[i] == pytest.approx(
            (pedal_last[i] - pedal_prev[i]) / (t_last - t_prev), rel=1e-9
        )
    assert math.dist(velocity_last, (0.0, 0.0, 0.0)) > 10.0


# -- faults -------------------------------------------------------------------------------------


async def test_force_dropout_freezes_the_force_timestamp_while_positions_go_on() -> None:
    robot, clock = make()
    await robot.enable()
    await robot.command((20.0, 0.0, 0.0))
    clock.step()
    before = await robot.read()
    robot.inject(ForceDropout(), duration_s=0.1)
    for _ in range(20):
        clock.step()
        state = await robot.read()
        assert state.force_timestamp_s == before.force_timestamp_s
        assert state.mcf_n == before.mcf_n
        assert state.timestamp_s == pytest.approx(clock.now())
    assert state.lengths_mm[0] > before.lengths_mm[0]
    clock.step(40)
    state = await robot.read()
    assert state.force_timestamp_s == pytest.approx(clock.now())
    assert state.mcf_n != before.mcf_n


async def test_force_frozen_sticks_the_value_with_a_fresh_timestamp() -> None:
    robot, clock = make()
    robot.external_force_n = 20.0
    clock.step()
    before = await robot.read()
    robot.inject(ForceFrozen(), duration_s=0.05)
    robot.external_force_n = 80.0
    values = []
    for _ in range(20):
        clock.step()
        state = await robot.read()
        values.append(state.mcf_n)
        assert state.force_timestamp_s == pytest.approx(clock.now())
    assert values == [before.mcf_n] * 20
    clock.step(10)
    assert (await robot.read()).mcf_n == pytest.approx(80.0, abs=3.0)


async def test_force_spike_reads_its_value_for_its_duration() -> None:
    robot, clock = make(QUIET)
    robot.inject(ForceSpike(value_n=180.0), at_s=0.1, duration_s=0.2)
    seen = {}
    for _ in range(200):
        clock.step()
        seen[round(clock.now(), 3)] = (await robot.read()).mcf_n
    assert seen[0.098] == 0.0
    assert all(seen[round(0.1 + 0.002 * k, 3)] == 180.0 for k in range(100))
    assert seen[0.3] == 0.0
    robot.inject(ForceSpike(value_n=900.0))
    state = await robot.read()
    assert state.mcf_n == 300.0
    assert RobotFlags.FORCE_SATURATED in state.flags


async def test_force_nan_and_position_nan() -> None:
    robot, clock = make()
    robot.inject(ForceNaN(), duration_s=0.01)
    robot.inject(PositionNaN(actuator=2), duration_s=0.01)
    state = await robot.read()
    assert math.isnan(state.mcf_n)
    assert math.isnan(state.lengths_mm[1])
    assert math.isfinite(state.lengths_mm[0]) and math.isfinite(state.lengths_mm[2])
    robot.inject(PositionNaN())
    assert all(math.isnan(length) for length in (await robot.read()).lengths_mm)
    robot.clear_faults()
    clock.step()
    state = await robot.read()
    assert math.isfinite(state.mcf_n)
    assert all(math.isfinite(length) for length in state.lengths_mm)


async def test_actuator_stall_stops_one_actuator_whatever_it_is_commanded() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((30.0, 30.0, 30.0))
    await run(robot, clock, 0.5)
    robot.inject(ActuatorStall(actuator=2))
    stuck = robot.true_lengths_mm[1]
    state = await run(robot, clock, 0.5)
    assert robot.true_lengths_mm[1] == stuck
    assert state.velocities_mm_s[1] == 0.0
    assert state.velocities_mm_s[0] == pytest.approx(30.0, abs=0.1)
    robot.clear_faults()
    state = await run(robot, clock, 0.5)
    assert state.velocities_mm_s[1] == pytest.approx(30.0, abs=0.1)


async def test_actuator_runaway_drives_regardless_until_an_estop() -> None:
    robot, clock = make(QUIET)
    start = robot.true_lengths_mm[0]
    robot.inject(ActuatorRunaway(actuator=1, speed_mm_s=-40.0))  # robot disabled, zero command
    state = await run(robot, clock, 1.0)
    assert state.velocities_mm_s[0] == pytest.approx(-40.0, abs=0.1)
    assert robot.true_lengths_mm[0] < start - 30.0
    assert state.velocities_mm_s[1:] == (0.0, 0.0)
    await robot.estop()
    state = await run(robot, clock, 0.2)
    assert state.velocities_mm_s[0] == 0.0


async def test_stroke_overrun_drives_through_the_end_and_flags_it() -> None:
    robot, clock = make(QUIET)
    robot.inject(StrokeOverrun(actuator=3, end="min", speed_mm_s=100.0, overshoot_mm=4.0))
    state = await run(robot, clock, 3.0)
    assert robot.true_lengths_mm[2] == pytest.approx(GEOMETRY.stroke_min_mm - 4.0)
    assert state.lengths_mm[2] < GEOMETRY.stroke_min_mm
    assert RobotFlags.STROKE_LIMIT in state.flags
    with pytest.raises(KinematicsError):
        forward(state.lengths_mm, GEOMETRY)


async def test_comm_timeout_raises_while_the_robot_keeps_moving() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((25.0, 0.0, 0.0))
    await run(robot, clock, 0.5)
    robot.inject(CommLoss(), duration_s=0.1)
    before = robot.true_lengths_mm[0]
    clock.step(10)
    with pytest.raises(CommTimeout):
        await robot.read()
    with pytest.raises(CommTimeout):
        await robot.command((0.0, 0.0, 0.0))
    with pytest.raises(CommTimeout):
        await robot.enable()
    with pytest.raises(CommTimeout):
        await robot.disable()
    assert robot.true_lengths_mm[0] > before  # the last set-point still holds
    clock.step(50)
    state = await robot.read()
    assert RobotFlags.COMM_FAULT in state.flags
    assert RobotFlags.ENABLED in state.flags
    clock.step()
    assert RobotFlags.COMM_FAULT not in (await robot.read()).flags


async def test_estop_works_while_communication_is_lost() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((25.0, 0.0, 0.0))
    await run(robot, clock, 0.5)
    robot.inject(CommLoss())
    await robot.estop()
    clock.step(100)
    robot.clear_faults()
    state = await robot.read()
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    assert RobotFlags.ESTOP_INPUT in state.flags


async def test_drive_fault_switches_the_drives_off_and_refuses_enable() -> None:
    robot, clock = make(QUIET)
    await robot.enable()
    await robot.command((25.0, 0.0, 0.0))
    await run(robot, clock, 0.3)
    robot.inject(DriveTrip(actuator=1), at_s=clock.now() + 0.01, duration_s=0.2)
    state = await run(robot, clock, 0.05)
    assert RobotFlags.DRIVE_FAULT in state.flags
    assert RobotFlags.ENABLED not in state.flags
    with pytest.raises(DriveFault):
        await robot.enable()
    state = await run(robot, clock, 0.3)
    assert RobotFlags.DRIVE_FAULT not in state.flags
    assert RobotFlags.ENABLED not in state.flags  # stays off until enabled again
    assert state.velocities_mm_s == (0.0, 0.0, 0.0)
    await robot.enable()
    assert RobotFlags.ENABLED in (await robot.read()).flags


def test_fault_arguments_are_checked_by_name() -> None:
    with pytest.raises(ValueError, match="actuator"):
        ActuatorStall(actuator=4)
    with pytest.raises(ValueError, match="speed_mm_s"):
        ActuatorRunaway(speed_mm_s=math.inf)
    with pytest.raises(ValueError, match="end"):
        StrokeOverrun(end="middle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="value_n"):
        ForceSpike(value_n=math.nan)
    robot, _ = make()
    with pytest.raises(ValueError, match="duration_s"):
        robot.inject(ForceNaN(), duration_s=0.0)
    assert set(FAULT_TYPES) == {
        "force_dropout",
        "force_frozen",
        "force_spike",
        "force_nan",
        "position_nan",
        "actuator_stall",
        "actuator_runaway",
        "stroke_overrun",
        "comm_timeout",
        "drive_fault",
    }
    assert FAULT_TYPES["force_spike"](value_n=50.0) == ForceSpike(value_n=50.0)  # type: ignore[call-arg]


async def test_faults_expire_and_are_listed_until_then() -> None:
    robot, clock = make()
    robot.inject(ForceNaN(), at_s=0.01, duration_s=0.01)
    assert len(robot.faults) == 1
    clock.step(3)
    assert math.isfinite((await robot.read()).mcf_n)
    clock.step(3)
    assert math.isnan((await robot.read()).mcf_n)
    clock.step(5)
    assert math.isfinite((await robot.read()).mcf_n)
    assert robot.faults == ()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("velocity_time_constant_s", 0.0),
        ("encoder_resolution_mm", -1.0),
        ("force_noise_n", -0.1),
        ("force_saturation_n", math.nan),
        ("patient_period_s", 0.0007),
        ("substep_s", True),
    ],
)
def test_sim_config_names_a_bad_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})  # type: ignore[arg-type]


def _reference_step(
    x: float, v: float, target: float, substeps: int, config: SimConfig
) -> tuple[float, float]:
    """The per-substep recurrence of the module docstring, written out independently."""
    dt = config.substep_s
    blend = 1.0 - math.exp(-dt / config.velocity_time_constant_s)
    max_dv = LIMITS.max_actuator_accel_mm_s2 * dt
    max_speed = LIMITS.max_actuator_speed_mm_s
    for _ in range(substeps):
        if v == target:
            v1 = v
        else:
            v1 = v + min(max((target - v) * blend, -max_dv), max_dv)
            v1 = min(max(v1, -max_speed), max_speed)
            if target == 0.0 and abs(v1) < 1e-3:
                v1 = 0.0
        x += (v + v1) * dt / 2.0
        if x <= GEOMETRY.stroke_min_mm:
            x, v1 = GEOMETRY.stroke_min_mm, max(v1, 0.0)
        elif x >= GEOMETRY.stroke_max_mm:
            x, v1 = GEOMETRY.stroke_max_mm, min(v1, 0.0)
        v = v1
    return x, v


@settings(max_examples=40, deadline=None)
@given(command_sequences)
async def test_block_integration_is_the_substep_recurrence(
    sequence: list[tuple[float, float, float, int]],
) -> None:
    # The closed form for blocks without a limit and the substep loop where one acts give the
    # recurrence itself, to rounding, whatever the commands (large steps, stops, end stops).
    robot, clock = make(QUIET)
    await robot.enable()
    substeps = round(PERIOD_S / QUIET.substep_s)
    limit = LIMITS.max_actuator_speed_mm_s
    x = list(robot.true_lengths_mm)
    v = list(robot.true_velocities_mm_s)
    for v1, v2, v3, hold in sequence:
        await robot.command((v1, v2, v3))
        targets = [min(max(u, -limit), limit) for u in (v1, v2, v3)]
        for _ in range(min(hold, 60)):
            clock.step()
            await robot.read()
            for i in range(3):
                x[i], v[i] = _reference_step(x[i], v[i], targets[i], substeps, QUIET)
            assert robot.true_lengths_mm == pytest.approx(x, abs=1e-9)
            assert robot.true_velocities_mm_s == pytest.approx(v, abs=1e-9)


async def test_a_command_between_block_ends_takes_effect_at_its_substep() -> None:
    # Commands at 5 ms ticks fall inside the 2 ms blocks: the physics re-bases there.
    clock = ManualClock(period_s=0.005)
    robot = SimRobot(DEVICE, clock.now, config=QUIET)
    await robot.enable()
    x, v = robot.true_lengths_mm[0], 0.0
    for tick, u in enumerate((40.0, 40.0, -25.0, 0.0, 0.0, 10.0) * 4):
        await robot.command((u, 0.0, 0.0))
        clock.step()
        await robot.read()
        x, v = _reference_step(x, v, u, round(0.005 / QUIET.substep_s), QUIET)
        assert robot.true_lengths_mm[0] == pytest.approx(x, abs=1e-9), tick
        assert robot.true_velocities_mm_s[0] == pytest.approx(v, abs=1e-9), tick
