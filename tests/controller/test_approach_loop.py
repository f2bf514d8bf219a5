"""The approach as the control loop runs it on the simulated robot: every session first brings
the pedal from where it stands to its path's start, under position control with every safety
trigger active, and the path-error trigger applies only from the end of the approach."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from controller.approach import REACHED_MM, start_point
from controller.clock import SimClock
from controller.device import load_default_device
from controller.experiments import arrays_from_chunks
from controller.kinematics import Vec3
from controller.loop import ControlLoop, PhaseChanged, SessionSummary, run_session
from controller.robot.patient import PatientProfile, Spasm, VirtualPatient
from controller.robot.sim import SimRobot
from controller.safety import SafetyEvent
from controller.session import SessionLimitError, SessionSpec
from controller.states import PHASE_CODES, Phase, State
from controller.trajectory import DEFAULT_CIRCLE

DEVICE = load_default_device()
REST_MM: Vec3 = DEFAULT_CIRCLE.point_at(0.0)
"""Where ``helrr controller`` places the simulated pedal at start-up (controller/link/runner.py)."""
SIM_HOME_MM: Vec3 = (0.0, -670.0, 470.0)
"""SimRobot's own home (SimConfig.home_mm): the circle's centre."""
LOW_LINE_START_MM: Vec3 = (0.0, -750.0, -390.0)
"""P₀ of a CPM line the robot can run whose straight way from the rest position leaves
actuator 1's stroke (and then the workspace)."""
APPROACH_CODE = PHASE_CODES["approach"]


def form_defaults(mode: str, **overrides: Any) -> SessionSpec:
    """The plan page's defaults (frontend/src/pages/SessionSetup.tsx): the spec's own defaults
    and a 600-s active phase."""
    return SessionSpec.model_validate(
        {"session_id": "s-1", "mode": mode, "duration_s": 600.0, **overrides}
    )


def pedal_speed(columns: dict[str, Any], mask: Any, period_s: float) -> Any:
    """Pedal speed over 0.1 s windows, mm/s (a tick's step is within the encoders' noise)."""
    pedal = np.stack([columns[f"pedal_{a}_mm"] for a in "xyz"], axis=1)[mask]
    n = round(0.1 / period_s)
    return np.linalg.norm(pedal[n:] - pedal[:-n], axis=1) / (n * period_s)


class Rig:
    """The simulated robot with a patient that rests during the approach, as the controller's
    runner has it (controller/link/runner.py), and pedals from the first phase after it."""

    def __init__(self, start: Vec3, *, profile: PatientProfile | None = None) -> None:
        self.clock = SimClock()
        self.patient = VirtualPatient(profile, seed=4)
        self.robot = SimRobot(DEVICE, self.clock.now, patient=self.patient, seed=4)
        self.robot.place(start)
        self.loop = ControlLoop(self.robot, DEVICE, self.clock)
        self.events: list[object] = []

    async def ready(self) -> None:
        # Arming waits for on-time ticks (controller.arming).
        await self.loop.run(until=lambda: self.loop.state is State.READY, max_ticks=500)
        assert self.loop.state is State.READY

    def drain(self) -> list[object]:
        self.events.extend(self.loop.events.drain())
        return self.events

    def phases(self) -> list[Phase]:
        return [e.phase for e in self.drain() if isinstance(e, PhaseChanged)]

    def safety(self) -> list[SafetyEvent]:
        return [e for e in self.drain() if isinstance(e, SafetyEvent)]

    async def through_approach(self, max_s: float = 40.0) -> None:
        """Run until the approach ended (or the session ended)."""
        loop = self.loop

        def over() -> bool:
            status = loop.status()
            return status.phase not in (None, Phase.APPROACH) or loop.state not in (
                State.RUNNING, State.PAUSED,
            )

        await loop.run(until=over, max_ticks=round(max_s / loop.period_s))

    def columns(self) -> dict[str, np.ndarray]:  # type: ignore[type-arg]
        return arrays_from_chunks(self.loop.telemetry.record.drain())


@pytest.mark.parametrize("mode", ["motomed", "cpm"])
@pytest.mark.parametrize("rest", [REST_MM, SIM_HOME_MM], ids=["runner-rest", "sim-home"])
async def test_a_default_session_approaches_from_rest_then_trains_without_a_fault(
    mode: str, rest: Vec3
) -> None:
    rig = Rig(rest)
    await rig.ready()
    spec = form_defaults(mode)
    trajectory = spec.trajectory.build()
    target = start_point(trajectory)
    rig.loop.start(spec)
    await rig.through_approach()
    assert rig.loop.state is State.RUNNING, rig.safety()
    assert rig.phases() == [Phase.APPROACH, Phase.ACTIVE]
    pedal = rig.loop.status().pedal_mm
    assert math.dist(pedal, target) <= REACHED_MM
    assert abs(trajectory.signed_error(pedal)) <= REACHED_MM
    # The approach took its planned time at 30 mm/s: length / speed plus one ramp.
    length = math.dist(rest, target)
    approach_s = rig.loop.status().time_s
    assert approach_s == pytest.approx(length / 30.0 + 30.0 / 50.0, abs=0.5)

    # Then the patient pedals (as the runner starts it) and the program runs on.
    rig.patient.start_task(trajectory, spec.mode, spec.direction)
    await rig.loop.run_for(round(15.0 / rig.loop.period_s))
    assert rig.loop.state is State.RUNNING
    assert rig.safety() == []
    rig.loop.stop()
    summary = await run_session(rig.loop, spec, max_s=5.0)
    assert summary.approach_s == pytest.approx(approach_s, abs=0.01)
    assert summary.approach_from_mm == pytest.approx(rest, abs=0.05)
    assert summary.approach_to_mm == target
    assert summary.cycles >= 1 and summary.rms_error_mm < 10.0

    columns = rig.columns()
    approach = columns["phase"] == APPROACH_CODE
    assert approach[0] and not approach[-1]
    assert np.all(np.diff(approach.astype(int)) <= 0)  # one approach, at the start
    # The pedal never went faster than the approach speed (with a little for the pull).
    speed = pedal_speed(columns, approach, rig.loop.period_s)
    assert speed.max() <= 30.0 * 1.1
    # The path error during the approach: far beyond the ±120 mm trigger for the CPM line from
    # the runner's rest (the fault at 0.0 s of issue 9), judged only once it is over.
    if mode == "cpm":  # (the circle's centre, where an approach may start, has no error)
        first_error = abs(columns["error_mm"][0])
        assert first_error == pytest.approx(abs(trajectory.signed_error(rest)), abs=0.5)
        if rest == REST_MM:
            assert first_error > DEVICE.limits.max_position_error_mm


@pytest.mark.parametrize(
    "start",
    [(0.0, -620.0, 360.0), (-100.0, -660.0, 380.0), (0.0, -560.0, 400.0), (-125.0, -680.0, 400.0)],
)
@pytest.mark.parametrize("mode", ["motomed", "cpm"])
async def test_starts_far_from_the_path_are_brought_to_its_start(
    mode: str, start: Vec3
) -> None:
    rig = Rig(start)
    await rig.ready()
    spec = form_defaults(mode, program={"approach_speed_mm_s": 60.0})
    target = start_point(spec.trajectory.build())
    assert math.dist(start, target) > 150.0
    rig.loop.start(spec)
    await rig.through_approach()
    assert rig.safety() == []
    assert rig.phases() == [Phase.APPROACH, Phase.ACTIVE]
    assert math.dist(rig.loop.status().pedal_mm, target) <= REACHED_MM


async def test_a_start_the_pedal_cannot_reach_safely_is_refused_and_nothing_moves() -> None:
    rig = Rig(REST_MM)
    await rig.ready()
    spec = form_defaults("cpm", trajectory={"kind": "line", "start_mm": LOW_LINE_START_MM})
    spec.validate_for(DEVICE)  # the path itself is in reach
    with pytest.raises(SessionLimitError) as caught:
        rig.loop.start(spec)
    assert caught.value.field == "trajectory"
    assert "leaves the actuators' strokes" in str(caught.value)
    assert "actuator 1 needs" in str(caught.value)
    await rig.loop.run_for(100)
    assert rig.loop.state is State.READY and rig.loop.session_id is None
    assert math.dist(rig.loop.status().pedal_mm, REST_MM) < 0.05


async def test_the_therapist_sets_the_approach_speed() -> None:
    rig = Rig(REST_MM)
    await rig.ready()
    rig.loop.start(form_defaults("cpm", program={"approach_speed_mm_s": 15.0}))
    await rig.through_approach(max_s=40.0)
    columns = rig.columns()
    approach = columns["phase"] == APPROACH_CODE
    speed = pedal_speed(columns, approach, rig.loop.period_s)
    assert 14.0 < speed.max() <= 15.0 * 1.1
    assert rig.loop.status().time_s == pytest.approx(300.0 / 15.0 + 15.0 / 50.0, abs=0.5)


async def test_a_pause_in_the_approach_holds_and_a_resume_goes_on_from_there() -> None:
    rig = Rig(REST_MM)
    await rig.ready()
    spec = form_defaults("cpm", program={"warmup_s": 2.0})
    rig.loop.start(spec)
    await rig.loop.run_for(round(3.0 / rig.loop.period_s))
    rig.loop.pause()
    await rig.loop.run_for(round(2.0 / rig.loop.period_s))
    held = rig.loop.status().pedal_mm
    await rig.loop.run_for(round(1.0 / rig.loop.period_s))
    assert rig.loop.state is State.PAUSED
    assert math.dist(rig.loop.status().pedal_mm, held) < 0.1
    rig.loop.resume()
    await rig.through_approach()
    assert rig.safety() == []
    # The warm-up follows the approach; pauses count toward neither.
    assert rig.phases() == [Phase.APPROACH, Phase.WARMUP]
    assert math.dist(rig.loop.status().pedal_mm, start_point(spec.trajectory.build())) <= 1.0


async def test_the_force_triggers_act_during_the_approach() -> None:
    # A spasm while the robot brings the pedal to the start: the spasm handling pauses, holds,
    # resumes, and the approach then finishes from where it stopped.
    profile = PatientProfile(spasms=(Spasm(at_s=2.0, amplitude_n=180.0, duration_s=0.5),))
    rig = Rig(REST_MM, profile=profile)
    await rig.ready()
    spec = form_defaults("cpm")
    rig.loop.start(spec)
    # The patient's spasm comes through its task; it does not pedal (cadence 0.1/min).
    rig.patient.start_task(spec.trajectory.build(), "cpm", "ccw", cadence_cpm=0.1)
    await rig.through_approach(max_s=40.0)
    spasms = [e for e in rig.safety() if e.kind == "spasm"]
    assert len(spasms) == 1
    assert rig.phases() == [Phase.APPROACH, Phase.ACTIVE]
    columns = rig.columns()
    at = int(np.searchsorted(columns["tick"], spasms[0].tick))
    assert columns["phase"][at] == APPROACH_CODE
    assert rig.loop.state is State.RUNNING


async def test_a_session_started_at_its_path_start_has_an_approach_of_no_time() -> None:
    spec = form_defaults("motomed")
    rig = Rig(start_point(spec.trajectory.build()))
    await rig.ready()
    rig.loop.start(spec)
    await rig.loop.run_for(5)
    assert rig.phases() == [Phase.APPROACH, Phase.ACTIVE]
    assert [e.tick for e in rig.drain() if isinstance(e, PhaseChanged)] == [0, 0]
    rig.loop.stop()
    summary = await run_session(rig.loop, spec, max_s=5.0)
    assert isinstance(summary, SessionSummary)
    assert summary.approach_s == 0.0
