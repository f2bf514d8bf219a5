"""The ``rom_limit`` trigger in the running loop: the supervisor estimates the patient's hip and
knee angles every tick from the pedal position, and a joint past its limit plus the margin ends
the session with a controlled stop (controller/safety.py, controller/leg.py)."""

from __future__ import annotations

import math

import numpy as np

from controller.leg import solve
from controller.loop import SessionSummary
from controller.safety import Action, SafetyEvent
from controller.session import LegSpec
from controller.states import State
from tests.controller.test_fault_injection import rig_telemetry
from tests.controller.test_leg import leg_spec
from tests.controller.test_loop import Rig, spec

T = 0.002


def slid_forward(leg: LegSpec, by_mm: float) -> LegSpec:
    """The same patient after sliding ``by_mm`` toward the robot on the seat."""
    return leg.model_copy(update={"hip_mm": (leg.hip_mm[0] + by_mm, leg.hip_mm[1])})


async def test_angles_are_estimated_every_tick_and_a_session_within_range_runs_on() -> None:
    rig = Rig()
    await rig.ready()
    leg = leg_spec()
    rig.begin(spec(duration_s=60.0, leg=leg))
    await rig.run_s(3.0)
    assert rig.loop.state is State.RUNNING
    assert not [e for e in rig.of(SafetyEvent) if e.kind == "rom_limit"]
    data = rig_telemetry(rig)
    last = data["tick"][-1]
    # The supervisor's estimate is the leg model's angle of the tick's pedal position (the
    # last recorded sample's tick is the supervisor's latest when no tick is buffered).
    sample = rig.loop.telemetry.last_sample()
    if sample is not None:
        y, z = float(sample["pedal_y_mm"]), float(sample["pedal_z_mm"])
    else:
        index = int(np.flatnonzero(data["tick"] == last)[0])
        y, z = float(data["pedal_y_mm"][index]), float(data["pedal_z_mm"][index])
    hip, knee = solve(y, z, leg.model())
    assert math.isclose(rig.loop.supervisor.hip_deg, hip, abs_tol=1e-9)
    assert math.isclose(rig.loop.supervisor.knee_deg, knee, abs_tol=1e-9)


async def test_a_knee_past_its_limit_plus_margin_ends_the_session_with_a_controlled_stop() -> None:
    rig = Rig()
    await rig.ready()
    leg = leg_spec(knee_flexion_deg=120.0)  # the path reaches 114.3° of knee flexion
    rig.begin(spec(duration_s=60.0, leg=leg))
    await rig.run_s(1.0)
    assert rig.loop.state is State.RUNNING
    # Injected: the patient slides 120 mm toward the robot, so the knee folds further.
    moved = slid_forward(leg, 120.0)
    rig.loop.supervisor.set_leg(moved)
    await rig.run_s(10.0)
    (event,) = [e for e in rig.of(SafetyEvent) if e.kind == "rom_limit"]
    assert event.action is Action.SAFE_STOP
    assert event.threshold == 125.0 and event.value > 125.0
    assert event.message.startswith("knee flexion") and "margin 5°" in event.message
    (summary,) = rig.of(SessionSummary)
    assert summary.final_state is State.STOPPED
    assert summary.reason == "safe stop: rom_limit"
    # Against the leg model on the recorded pedal positions: the first tick past the
    # threshold is the event's tick.
    data = rig_telemetry(rig)
    ticks = data["tick"]
    after = ticks >= round(1.0 / T)
    knees = np.array([solve(y, z, moved.model())[1] for y, z in
                      zip(data["pedal_y_mm"], data["pedal_z_mm"], strict=True)])  # fmt: skip
    first = int(ticks[np.flatnonzero(after & (knees > 125.0))[0]])
    assert event.tick == first
    assert math.isclose(event.value, float(knees[ticks == first][0]), abs_tol=1e-9)
    # A controlled stop: the command ramps down at the acceleration cap, not cut to zero.
    speed = np.max(np.abs(np.stack([data[f"cmd{i}_mm_s"] for i in (1, 2, 3)])), axis=0)
    at = int(np.flatnonzero(ticks == first)[0])
    assert speed[at - 1] > 0.0 and speed[-1] == 0.0


async def test_sessions_without_a_leg_have_no_rom_checks() -> None:
    rig = Rig()
    await rig.ready()
    rig.begin(spec(duration_s=60.0))
    await rig.run_s(0.5)
    assert rig.loop.supervisor.leg is None and math.isnan(rig.loop.supervisor.knee_deg)
