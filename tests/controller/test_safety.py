from __future__ import annotations

import dataclasses
import math
import random

import pytest

from controller.device import load_default_device
from controller.robot.base import RobotFlags
from controller.safety import (
    ACTIONS,
    OK,
    Action,
    Kind,
    SafetyEvent,
    SafetyInputs,
    SafetySupervisor,
    SupervisorFlags,
    Verdict,
)
from controller.session import SafetyConfig

DEVICE = load_default_device()
LIMITS = DEVICE.limits
GEOMETRY = DEVICE.geometry
T = 0.002
MID_MM = 0.5 * (GEOMETRY.stroke_min_mm + GEOMETRY.stroke_max_mm)
ENABLED = int(RobotFlags.ENABLED)


class Feed:
    """Healthy inputs tick after tick: a noisy force, fresh timestamps, actuators at rest."""

    def __init__(self, config: SafetyConfig | None = None, period_s: float = T) -> None:
        self.config = config or SafetyConfig()
        self.period_s = period_s
        self.supervisor = SafetySupervisor(LIMITS, GEOMETRY, self.config, period_s)
        self.inputs = SafetyInputs(lengths_mm=(MID_MM, MID_MM, MID_MM), flags=ENABLED)
        self.rng = random.Random(1)
        self.tick = 0

    def step(self, **changes: object) -> Verdict:
        s = self.inputs
        s.tick = self.tick
        s.time_s = self.tick * self.period_s
        s.now_s = s.time_s
        s.timestamp_s = s.time_s
        s.force_timestamp_s = s.time_s
        s.mcf_n = self.rng.gauss(0.0, 0.5)
        s.mcf_filtered_n = 0.1 * s.mcf_n
        for name, value in changes.items():
            setattr(s, name, value)
        self.tick += 1
        return self.supervisor.check(s)

    def run(self, ticks: int, **changes: object) -> list[Verdict]:
        return [self.step(**changes) for _ in range(ticks)]


def only_event(verdict: Verdict) -> SafetyEvent:
    assert len(verdict.events) == 1, verdict
    return verdict.events[0]


def test_healthy_ticks_return_the_shared_ok_verdict() -> None:
    feed = Feed()
    verdicts = feed.run(2000)
    assert all(v is OK for v in verdicts)
    assert OK.ok and not Verdict(Action.FAULT).ok


def test_every_kind_has_an_action_and_a_distinct_value() -> None:
    assert set(ACTIONS) == set(Kind)
    assert len({k.value for k in Kind}) == len(Kind)
    assert all(flag.value >= 1 << 16 for flag in SupervisorFlags if flag)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lengths_mm", (MID_MM, math.nan, MID_MM)),
        ("velocities_mm_s", (math.inf, 0.0, 0.0)),
        ("commanded_mm_s", (0.0, 0.0, -math.inf)),
        ("pedal_mm", (math.nan, 0.0, 0.0)),
        ("mcf_n", math.nan),
        ("mcf_filtered_n", math.nan),
        ("timestamp_s", math.nan),
        ("force_timestamp_s", math.inf),
        ("error_mm", math.nan),
    ],
)
def test_non_finite_anywhere_faults_once_and_names_the_field(field: str, value: object) -> None:
    feed = Feed()
    feed.run(10)
    verdict = feed.step(**{field: value})
    event = next(e for e in verdict.events if e.kind == "non_finite")
    assert verdict.action is Action.FAULT
    assert event.value >= 1.0 and event.threshold == 0.0
    assert field in event.message
    assert event.tick == 10 and event.time_s == pytest.approx(10 * T)
    # Edge-triggered: the persisting condition is not reported again.
    assert all(e.kind != "non_finite" for e in feed.step(**{field: value}).events)


def test_pedal_and_error_are_not_judged_when_kinematics_failed() -> None:
    feed = Feed()
    verdict = feed.step(pedal_mm=(math.nan,) * 3, error_mm=math.nan, kinematics_error="singular")
    event = only_event(verdict)
    assert (event.kind, event.message, verdict.action) == ("kinematics", "singular", Action.FAULT)


def test_non_finite_counts_every_bad_value() -> None:
    feed = Feed()
    verdict = feed.step(lengths_mm=(math.nan, math.nan, MID_MM), mcf_n=math.inf)
    event = next(e for e in verdict.events if e.kind == "non_finite")
    assert event.value == 3.0


@pytest.mark.parametrize(
    ("flag", "kind", "action"),
    [
        (RobotFlags.ESTOP_INPUT, "estop_input", Action.ESTOP),
        (RobotFlags.DRIVE_FAULT, "drive_fault", Action.FAULT),
        (RobotFlags.STROKE_LIMIT, "stroke_limit", Action.FAULT),
    ],
)
def test_robot_flags(flag: RobotFlags, kind: str, action: Action) -> None:
    feed = Feed()
    verdict = feed.step(flags=ENABLED | int(flag))
    event = only_event(verdict)
    assert (event.kind, event.action, verdict.action) == (kind, action, action)
    assert event.value == 1.0 and event.threshold == 0.0


def test_estop_request_outranks_a_fault_in_the_same_tick() -> None:
    feed = Feed()
    verdict = feed.step(estop_requested=True, flags=ENABLED | int(RobotFlags.DRIVE_FAULT))
    assert verdict.action is Action.ESTOP
    assert {e.kind for e in verdict.events} == {"estop_request", "drive_fault"}


def test_mcf_limit_is_the_session_limit_in_a_session_else_the_hard_cap() -> None:
    feed = Feed(SafetyConfig(mcf_limit_n=150.0))
    assert feed.step(mcf_n=160.0) is OK
    assert feed.step(mcf_n=-LIMITS.max_mcf_n) is OK
    event = only_event(feed.step(mcf_n=-(LIMITS.max_mcf_n + 1.0)))
    assert (event.kind, event.threshold) == ("mcf_limit", LIMITS.max_mcf_n)
    assert event.value == pytest.approx(LIMITS.max_mcf_n + 1.0)
    feed.step()
    event = only_event(feed.step(mcf_n=160.0, session_active=True))
    assert (event.kind, event.value, event.threshold) == ("mcf_limit", 160.0, 150.0)
    assert feed.step(mcf_n=150.0, session_active=True) is OK


def test_force_saturation_flag() -> None:
    feed = Feed()
    flags = ENABLED | int(RobotFlags.FORCE_SATURATED)
    event = only_event(feed.step(flags=flags, mcf_n=-200.0))
    assert (event.kind, event.value, event.threshold) == (
        "force_saturated",
        200.0,
        LIMITS.max_mcf_n,
    )


def test_stale_position_and_force_beyond_two_periods() -> None:
    feed = Feed()
    feed.run(5)
    at_bound = feed.tick * T - 2 * T
    assert feed.step(timestamp_s=at_bound, force_timestamp_s=at_bound) is OK
    stale = feed.tick * T - 2 * T - 1e-4
    event = only_event(feed.step(timestamp_s=stale))
    assert event.kind == "stale_position"
    assert event.value == pytest.approx(2 * T + 1e-4) and event.threshold == pytest.approx(2 * T)
    stale = feed.tick * T - 0.05
    event = only_event(feed.step(force_timestamp_s=stale))
    assert event.kind == "stale_force" and event.value == pytest.approx(0.05)


def test_stale_bound_follows_the_configured_periods() -> None:
    feed = Feed(SafetyConfig(stale_periods=5.0), period_s=0.01)
    feed.run(10)
    assert feed.step(timestamp_s=feed.tick * 0.01 - 0.049) is OK
    assert only_event(feed.step(timestamp_s=feed.tick * 0.01 - 0.051)).kind == "stale_position"


def test_frozen_force_is_told_from_a_live_constant_push() -> None:
    feed = Feed(SafetyConfig(frozen_force_s=0.1))
    frozen_ticks = feed.supervisor.frozen_ticks
    assert frozen_ticks == 50
    # A steady 40 N push with sensor noise is never frozen.
    rng = random.Random(3)
    assert all(feed.step(mcf_n=40.0 + rng.gauss(0.0, 0.5)) is OK for _ in range(500))
    verdicts = feed.run(frozen_ticks, mcf_n=41.25)
    assert all(v is OK for v in verdicts[:-1])
    event = only_event(verdicts[-1])
    assert event.kind == "frozen_force"
    assert event.value == pytest.approx(0.1) and event.threshold == 0.1
    assert "41.25" in event.message


def test_stroke_guard_is_half_the_margin_inside_the_stroke() -> None:
    feed = Feed()
    low = GEOMETRY.stroke_min_mm + 0.5 * LIMITS.stroke_margin_mm
    high = GEOMETRY.stroke_max_mm - 0.5 * LIMITS.stroke_margin_mm
    assert feed.step(lengths_mm=(low, MID_MM, high)) is OK
    event = only_event(feed.step(lengths_mm=(MID_MM, low - 0.01, MID_MM)))
    assert (event.kind, event.threshold) == ("stroke_limit", low)
    assert "actuator 2" in event.message and "below" in event.message
    assert feed.step(lengths_mm=(MID_MM, MID_MM, MID_MM)) is OK
    event = only_event(feed.step(lengths_mm=(MID_MM, MID_MM, high + 1.0)))
    assert (event.value, event.threshold) == (high + 1.0, high)
    assert "actuator 3" in event.message and "above" in event.message


def test_position_error_and_link_only_judged_in_a_session() -> None:
    bound = LIMITS.max_position_error_mm
    feed = Feed()
    assert feed.step(error_mm=bound + 10.0, link_ok=False) is OK
    verdict = feed.step(error_mm=-(bound + 10.0), link_ok=False, session_active=True)
    kinds = {e.kind: e for e in verdict.events}
    assert set(kinds) == {"position_error", "link_lost"}
    assert kinds["position_error"].value == bound + 10.0
    assert kinds["position_error"].threshold == bound
    assert kinds["link_lost"].action is Action.HOLD
    assert verdict.action is Action.FAULT


def test_link_lost_holds_once_until_restored() -> None:
    feed = Feed()
    verdict = feed.step(link_ok=False, session_active=True)
    assert verdict.action is Action.HOLD and only_event(verdict).kind == "link_lost"
    assert all(v is OK for v in feed.run(100, link_ok=False, session_active=True))
    assert feed.step(link_ok=True, session_active=True) is OK
    assert feed.step(link_ok=False, session_active=True).action is Action.HOLD


def test_session_position_error_bound() -> None:
    feed = Feed(SafetyConfig(max_position_error_mm=30.0))
    assert feed.step(error_mm=30.0, session_active=True) is OK
    event = only_event(feed.step(error_mm=30.5, session_active=True))
    assert event.threshold == 30.0


def test_missed_deadline_streak() -> None:
    feed = Feed(SafetyConfig(max_missed_deadlines=3))
    assert feed.step(missed_deadlines=2) is OK
    event = only_event(feed.step(missed_deadlines=3))
    assert (event.kind, event.value, event.threshold) == ("deadline_streak", 3.0, 3.0)


def lagged(velocity: float, command: float, tau_s: float, accel: float, dt: float) -> float:
    """One step of an actuator that follows its command through a rate-limited lag."""
    change = (command - velocity) * (1.0 - math.exp(-dt / tau_s))
    return velocity + max(-accel * dt, min(accel * dt, change))


def test_an_actuator_that_follows_its_commands_never_trips_motion_checks() -> None:
    feed = Feed()
    accel = LIMITS.max_actuator_accel_mm_s2
    velocity = [0.0, 0.0, 0.0]
    for tick in range(3000):
        # A step up, a reversal and an abrupt stop to zero, like a fault's zero command.
        command = 150.0 if tick < 500 else (-120.0 if tick < 1500 else 0.0)
        commands = (command, -0.5 * command, 0.0)
        for _ in range(4):
            velocity = [
                lagged(v, c, 0.05, accel, T / 4) for v, c in zip(velocity, commands, strict=True)
            ]
        measured = (velocity[0], velocity[1], velocity[2])
        assert feed.step(commanded_mm_s=commands, velocities_mm_s=measured) is OK, tick


def test_runaway_with_zero_command_is_caught_after_the_window() -> None:
    feed = Feed(SafetyConfig(runaway_s=0.1, motion_tolerance_mm_s=20.0))
    window = feed.supervisor.runaway_ticks
    verdicts = feed.run(window, velocities_mm_s=(0.0, 0.0, 30.0))
    assert all(v is OK for v in verdicts[:-1])
    event = only_event(verdicts[-1])
    assert (event.kind, event.threshold, event.action) == ("runaway", 20.0, Action.FAULT)
    assert event.value == pytest.approx(30.0) and "actuator 3" in event.message


def test_moving_against_the_command_is_a_runaway() -> None:
    feed = Feed()
    for _ in range(200):
        feed.step(commanded_mm_s=(40.0, 0.0, 0.0), velocities_mm_s=(40.0, 0.0, 0.0))
    verdicts = feed.run(
        feed.supervisor.runaway_ticks,
        commanded_mm_s=(40.0, 0.0, 0.0),
        velocities_mm_s=(-30.0, 0.0, 0.0),
    )
    assert only_event(verdicts[-1]).kind == "runaway"


def test_motion_with_the_drives_off_is_a_runaway_but_braking_is_not_a_stall() -> None:
    feed = Feed()
    for _ in range(200):
        feed.step(commanded_mm_s=(100.0, 0.0, 0.0), velocities_mm_s=(100.0, 0.0, 0.0))
    # An e-stop brakes far faster than a controlled stop: no stall, no runaway.
    estop = int(RobotFlags.ESTOP_INPUT | RobotFlags.BRAKE_ENGAGED)
    still = (0.0, 0.0, 0.0)
    verdict = feed.step(flags=estop, commanded_mm_s=still, velocities_mm_s=still)
    assert [e.kind for e in verdict.events] == ["estop_input"]
    assert all(v is OK for v in feed.run(300, flags=estop))
    verdicts = feed.run(feed.supervisor.runaway_ticks, flags=0, velocities_mm_s=(0.0, 25.0, 0.0))
    assert only_event(verdicts[-1]).kind == "runaway"


def test_stall_when_a_command_is_not_followed() -> None:
    feed = Feed(SafetyConfig(stall_s=0.3))
    verdicts = feed.run(400, commanded_mm_s=(0.0, 60.0, 0.0))
    tripped = [i for i, v in enumerate(verdicts) if v is not OK]
    assert len(tripped) == 1
    event = only_event(verdicts[tripped[0]])
    assert event.kind == "stall" and "actuator 2" in event.message
    # The model needs a few ticks to expect more than the tolerance, then the window runs.
    assert feed.supervisor.stall_ticks <= tripped[0] < feed.supervisor.stall_ticks + 20
    assert feed.supervisor.expected_velocities_mm_s[1] == pytest.approx(60.0, abs=0.5)


def test_spasm_after_the_minimum_time_above_threshold_while_running() -> None:
    feed = Feed(SafetyConfig(spasm_threshold_n=120.0, spasm_min_s=0.1))
    needed = feed.supervisor.spasm_ticks
    assert needed == 50
    # Not running: never a spasm.
    assert all(v is OK for v in feed.run(200, mcf_filtered_n=150.0))
    verdicts = feed.run(needed, mcf_filtered_n=-150.0, running=True)
    assert all(v is OK for v in verdicts[:-1])
    event = only_event(verdicts[-1])
    assert (event.kind, event.action, event.value, event.threshold) == (
        "spasm",
        Action.SPASM_PAUSE,
        150.0,
        120.0,
    )
    # The same spasm, held on, is not counted again.
    assert all(v is OK for v in feed.run(200, mcf_filtered_n=-150.0, running=True))
    assert feed.supervisor.spasm_count == 1


def test_a_dip_below_threshold_restarts_the_spasm_timer() -> None:
    feed = Feed()
    needed = feed.supervisor.spasm_ticks
    feed.run(needed - 1, mcf_filtered_n=130.0, running=True)
    feed.step(mcf_filtered_n=100.0, running=True)
    verdicts = feed.run(needed, mcf_filtered_n=130.0, running=True)
    assert all(v is OK for v in verdicts[:-1]) and verdicts[-1].action is Action.SPASM_PAUSE


def spasm(feed: Feed) -> Verdict:
    feed.run(10, running=True)
    return feed.run(feed.supervisor.spasm_ticks, mcf_filtered_n=200.0, running=True)[-1]


def test_more_than_max_spasms_in_the_window_is_a_safe_stop() -> None:
    feed = Feed(SafetyConfig(max_spasms=3, spasm_window_s=60.0))
    assert [spasm(feed).action for _ in range(3)] == [Action.SPASM_PAUSE] * 3
    verdict = spasm(feed)
    event = only_event(verdict)
    assert (event.kind, event.value, event.threshold, verdict.action) == (
        "spasm_limit",
        4.0,
        3.0,
        Action.SAFE_STOP,
    )


def test_spasms_further_apart_than_the_window_never_stop_the_session() -> None:
    feed = Feed(SafetyConfig(max_spasms=1, spasm_window_s=1.0))
    assert spasm(feed).action is Action.SPASM_PAUSE
    feed.run(round(1.0 / T))
    assert feed.supervisor.spasm_count == 0
    assert spasm(feed).action is Action.SPASM_PAUSE


def test_reset_rearms_conditions_that_persist() -> None:
    feed = Feed()
    assert feed.step(flags=ENABLED | int(RobotFlags.DRIVE_FAULT)).action is Action.FAULT
    assert feed.step(flags=ENABLED | int(RobotFlags.DRIVE_FAULT)) is OK
    feed.supervisor.reset()
    assert feed.step(flags=ENABLED | int(RobotFlags.DRIVE_FAULT)).action is Action.FAULT


def test_configure_applies_new_thresholds_and_period() -> None:
    feed = Feed()
    feed.supervisor.configure(
        SafetyConfig(spasm_min_s=0.2, mcf_limit_n=100.0, spasm_threshold_n=80.0), period_s=0.01
    )
    assert feed.supervisor.spasm_ticks == 20
    assert feed.supervisor.stale_s == pytest.approx(0.02)
    assert feed.supervisor.mcf_limit_n == 100.0
    feed.supervisor.configure(SafetyConfig())
    assert feed.supervisor.period_s == 0.01


def test_trigger_and_check_command() -> None:
    supervisor = SafetySupervisor(LIMITS, GEOMETRY, SafetyConfig(), T)
    verdict = supervisor.trigger(
        Kind.LOOP_STALL, value=0.05, threshold=0.02, tick=7, time_s=0.014, message="stalled"
    )
    assert verdict.action is Action.FAULT
    assert only_event(verdict) == SafetyEvent(
        "loop_stall", 0.05, 0.02, 7, 0.014, "stalled", Action.FAULT
    )
    assert supervisor.check_command((1.0, 2.0, 3.0), 1, T) is OK
    verdict = supervisor.check_command((1.0, math.nan, math.inf), 2, 2 * T)
    event = only_event(verdict)
    assert (event.kind, event.value, verdict.action) == ("non_finite", 2.0, Action.FAULT)
    assert "planned actuator command" in event.message


def test_bad_period_is_refused() -> None:
    with pytest.raises(ValueError, match="period_s"):
        SafetySupervisor(LIMITS, GEOMETRY, SafetyConfig(), 0.0)


def test_events_are_immutable() -> None:
    event = SafetyEvent("spasm", 1.0, 0.5, 1, 0.002, "x")
    with pytest.raises(dataclasses.FrozenInstanceError):
        event.kind = "other"  # type: ignore[misc]


def test_non_finite_report_skips_the_pedal_when_kinematics_failed() -> None:
    feed = Feed()
    verdict = feed.step(pedal_mm=(math.nan,) * 3, mcf_n=math.nan, kinematics_error="unreachable")
    events = {e.kind: e for e in verdict.events}
    assert set(events) == {"non_finite", "kinematics"}
    assert events["non_finite"].value == 1.0
    assert "mcf_n" in events["non_finite"].message
    assert "pedal_mm" not in events["non_finite"].message
