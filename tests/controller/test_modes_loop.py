"""Training modes and segments in the simulated loop (issue 13 part 2): passive, active-assisted
and active segments run in order for their running time, from the robot's rest position with
the plan form's defaults; a therapist's reversal goes through a controlled stop; the spasm
responses hold, release and reverse move the pedal along the path as they say."""

from __future__ import annotations

import numpy as np
import pytest

from controller.loop import (
    DirectionChanged,
    ParamsChanged,
    PhaseChanged,
    SegmentStarted,
    StateChanged,
    run_session,
)
from controller.robot.patient import PatientProfile, Spasm
from controller.safety import SafetyEvent
from controller.session import DEFAULT_ASSIST_MIN_SPEED_MM_S, SessionSpec
from controller.states import PHASE_CODES, Phase, State, TransitionError
from controller.trajectory import DEFAULT_CIRCLE
from tests.controller.test_fault_injection import rig_telemetry
from tests.controller.test_loop import LIMITS, LINE_START, Rig, columns

T = 0.002
REST_MM = DEFAULT_CIRCLE.point_at(0.0)
"""Where ``helrr controller`` places the simulated pedal at start-up (the path's start)."""


def segmented(*segments: dict[str, object], **overrides: object) -> SessionSpec:
    data: dict[str, object] = {"session_id": "seg-1", "mode": "motomed", "segments": segments}
    data.update(overrides)
    return SessionSpec.model_validate(data)


async def until_first_segment(rig: Rig) -> None:
    await rig.loop.run(until=lambda: bool(rig.of(SegmentStarted)), max_ticks=10**5)


def steady(values: np.ndarray, mask: np.ndarray, skip: int = 400) -> np.ndarray:
    """The values where ``mask`` holds, past the first ``skip`` ticks of it (ramps)."""
    selected: np.ndarray = values[mask][skip:]
    return selected


async def test_segments_run_in_order_for_their_running_time_from_rest() -> None:
    rig = Rig(start=REST_MM, patient=False, approach=True)
    await rig.ready()
    session = segmented(
        {"training": "passive", "duration_s": 2.0, "label": "warm"},
        {"training": "active_assisted", "duration_s": 2.0},
        {"training": "active", "duration_s": 1.0, "direction": "cw",
         "params": {"f_i_n": 8.0}},
    )  # fmt: skip
    rig.begin(session)
    summary = await run_session(rig.loop, session, max_s=20.0)
    assert summary.final_state is State.STOPPED and summary.reason == "program complete"

    starts = rig.of(SegmentStarted)
    assert [(s.index, s.training, s.direction, s.label) for s in starts] == [
        (0, "passive", "ccw", "warm"), (1, "active_assisted", "ccw", ""),
        (2, "active", "cw", ""),
    ]  # fmt: skip
    assert [e.phase for e in rig.of(PhaseChanged)] == [
        Phase.APPROACH, Phase.PASSIVE, Phase.ASSISTED, Phase.ACTIVE,
    ]  # fmt: skip
    change = rig.of(ParamsChanged)
    assert len(change) == 1 and change[0].after.f_i_n == 8.0 and change[0].source == "controller"
    assert change[0].tick == starts[2].tick

    data = columns(rig.loop.telemetry.record.drain())
    running = data["state"] == 2
    phase = data["phase"]
    for name, ticks in (("passive", 1000), ("assisted", 1000), ("active", 500)):
        assert np.count_nonzero(running & (phase == PHASE_CODES[name])) == ticks
    # The patient works in the assisted and active segments: those are the active figures.
    assert summary.active_s == pytest.approx(3.0)
    v_t = data["v_t_mm_s"]
    # Passive at the program's 50 mm/s, counter-clockwise (+tangent).
    assert steady(v_t, running & (phase == 4)) == pytest.approx(50.0, abs=1e-6)
    # No patient: the assisting minimum keeps the pedal going; FPVC alone stalls it.
    assisted = steady(v_t, running & (phase == 5), skip=0)
    assert assisted == pytest.approx(DEFAULT_ASSIST_MIN_SPEED_MM_S, abs=1e-6)
    assert np.all(v_t[running & (phase == 1)] == 0.0)


async def test_an_assisting_minimum_gives_way_to_a_stronger_patient() -> None:
    rig = Rig(start=REST_MM, approach=True, profile=PatientProfile(strength_n=150.0))
    await rig.ready()
    session = segmented({"training": "active_assisted", "duration_s": 6.0, "min_speed_mm_s": 15.0})
    rig.begin(session)
    await run_session(rig.loop, session, max_s=20.0)
    data = columns(rig.loop.telemetry.record.drain())
    v_t = data["v_t_mm_s"][(data["state"] == 2) & (data["phase"] == 5)]
    assert np.all(v_t >= 15.0 - 1e-9)  # never below the minimum, in the direction of travel
    assert np.max(v_t) > 40.0  # the patient's push drives it faster (FPVC unchanged)


async def test_cpm_assisted_without_a_push_shuttles_at_the_minimum() -> None:
    rig = Rig(start=LINE_START, patient=False)
    await rig.ready()
    session = segmented({"training": "active_assisted", "duration_s": 30.0,
                         "min_speed_mm_s": 40.0}, mode="cpm")  # fmt: skip
    rig.begin(session)
    await run_session(rig.loop, session, max_s=40.0)
    data = columns(rig.loop.telemetry.record.drain())
    v_t = data["v_t_mm_s"][(data["state"] == 2) & (data["phase"] == 5)]
    # 250 mm at 40 mm/s: both headings within 30 s, and the pedal never stalls mid-way.
    assert np.any(v_t > 39.9) and np.any(v_t < -39.9)
    assert np.count_nonzero(np.abs(v_t) < 1.0) < 0.1 * len(v_t)


async def test_a_reversal_stops_under_control_then_turns_the_other_way() -> None:
    rig = Rig(start=REST_MM, patient=False, approach=True)
    await rig.ready()
    session = segmented({"training": "passive", "duration_s": 4.0})
    rig.begin(session)
    await until_first_segment(rig)
    t_reverse = rig.clock.now() + 1.5
    asked_at: list[int] = []

    def reverse() -> None:
        asked_at.append(rig.loop.status().tick + 1)  # the session tick that applies it
        rig.loop.reverse(request_id="r-9", by="therapist1")

    await rig.play(t_reverse + 2.0, {t_reverse: reverse})
    changed = rig.of(DirectionChanged)
    assert len(changed) == 1
    event = changed[0]
    assert (event.direction, event.cause, event.by, event.request_id) == (
        "cw", "therapist", "therapist1", "r-9",
    )  # fmt: skip
    data = rig_telemetry(rig)
    asked = asked_at[0]
    v_t = data["v_t_mm_s"]
    assert np.all(v_t[:asked][-100:] == pytest.approx(50.0, abs=1e-6))
    # From the request to the flip: nothing planned, the command ramps to rest at the cap.
    assert np.all(v_t[asked : event.tick] == 0.0)
    speed = np.max(np.abs(np.stack([data[f"cmd{i}_mm_s"] for i in (1, 2, 3)])), axis=0)
    step = LIMITS.max_actuator_accel_mm_s2 * T
    assert np.all(np.diff(speed[asked : event.tick]) <= step + 1e-9)
    assert speed[event.tick - 1] == 0.0
    assert np.all(v_t[event.tick + 400 :] == pytest.approx(-50.0, abs=1e-6))
    # The stop ran in the segment: the program still ends after its 4 s of running time.
    assert rig.loop.state is State.RUNNING
    summary = await run_session(rig.loop, session, max_s=5.0)
    assert summary.reason == "program complete"
    rest = columns(rig.loop.telemetry.record.drain())
    passive = np.count_nonzero((data["state"] == 2) & (data["phase"] == 4)) + np.count_nonzero(
        (rest["state"] == 2) & (rest["phase"] == 4)
    )
    assert passive == 2000


async def test_reversal_is_refused_for_cpm_outside_running_and_in_the_approach() -> None:
    rig = Rig(start=LINE_START)
    await rig.ready()
    with pytest.raises(TransitionError, match="state ready"):
        rig.loop.reverse()
    rig.begin(segmented({"training": "passive", "duration_s": 5.0}, mode="cpm"))
    await rig.run_s(0.2)
    with pytest.raises(TransitionError, match="CPM"):
        rig.loop.reverse()

    far = Rig(start=(0.0, -670.0, 620.0), approach=True)
    await far.ready()
    far.begin(segmented({"training": "active", "duration_s": 5.0}))
    await far.run_s(0.1)
    with pytest.raises(TransitionError, match="approach"):
        far.loop.reverse()
    await until_first_segment(far)
    far.loop.pause()
    await far.run_s(0.1)
    with pytest.raises(TransitionError, match="paused"):
        far.loop.reverse()


def spasm_session(response: str, mode: str = "motomed") -> SessionSpec:
    return segmented(
        {"training": "passive", "duration_s": 20.0},
        mode=mode,
        safety={"spasm_response": response, "spasm_release_mm": 20.0,
                "spasm_release_speed_mm_s": 10.0, "spasm_pause_s": 2.0},
    )  # fmt: skip


async def spasm_run(response: str) -> tuple[Rig, dict[str, np.ndarray], SafetyEvent]:
    # 40 N of the patient cannot reach the 120 N threshold; one 180 N spasm, ≈ 3.7 s into the
    # segment (the approach from the rest position takes 5.3 s).
    profile = PatientProfile(strength_n=40.0, spasms=(Spasm(at_s=9.0, amplitude_n=180.0,
                                                             duration_s=0.5),))  # fmt: skip
    rig = Rig(start=REST_MM, profile=profile, seed=5, approach=True)
    await rig.ready()
    session = spasm_session(response)
    rig.begin(session)
    await until_first_segment(rig)
    await rig.run_s(12.0)
    spasm = next(e for e in rig.of(SafetyEvent) if e.kind == "spasm")
    return rig, rig_telemetry(rig), spasm


def along(data: dict[str, np.ndarray]) -> np.ndarray:
    """The pedal's arc length on the circle, unwrapped, mm."""
    return np.unwrap(data["path_phase"] * 2.0 * np.pi) * DEFAULT_CIRCLE.radius_mm


@pytest.mark.parametrize("response", ["hold", "release", "reverse"])
async def test_spasm_responses_move_the_pedal_as_they_say(response: str) -> None:
    rig, data, spasm = await spasm_run(response)
    tick = spasm.tick
    s = along(data)
    at_spasm = s[tick]
    resumed = next(e for e in rig.of(StateChanged)
                   if e.to_state is State.RUNNING and e.tick > tick)  # fmt: skip
    hold = s[tick : resumed.tick]
    v_t = data["v_t_mm_s"]
    if response == "hold":
        # Ramped to rest ahead, never back; held still until the resume.
        assert np.min(hold) >= at_spasm - 0.5
        assert np.max(hold) - at_spasm < 10.0
        assert not rig.of(DirectionChanged)
    else:
        # Backed off about 20 mm along the path (against the travel) at ≤ 10 mm/s, then held.
        back = at_spasm - np.min(hold)
        assert 15.0 < back < 25.0
        backing = v_t[tick : resumed.tick]
        assert np.min(backing) == pytest.approx(-10.0, abs=1e-6)
        assert np.all(backing >= -10.0 - 1e-9)
        # The hold of the spasm pause (2 s) follows the back-off.
        assert (resumed.tick - tick) * T > 2.0 + 20.0 / 10.0
    after = v_t[resumed.tick + 500 : resumed.tick + 1500]
    if response == "reverse":
        changed = rig.of(DirectionChanged)
        assert len(changed) == 1
        assert (changed[0].direction, changed[0].cause, changed[0].by) == ("cw", "spasm", None)
        assert changed[0].tick == resumed.tick
        assert np.all(after < 0.0)
    else:
        assert np.all(after > 0.0)


@pytest.mark.parametrize(("response", "sign"), [("release", 1.0), ("reverse", -1.0)])
async def test_a_cpm_spasm_reverse_turns_the_shuttle_back(response: str, sign: float) -> None:
    profile = PatientProfile(strength_n=40.0, spasms=(Spasm(at_s=2.0, amplitude_n=180.0,
                                                             duration_s=0.5),))  # fmt: skip
    rig = Rig(start=LINE_START, profile=profile, seed=5)
    await rig.ready()
    rig.begin(spasm_session(response, "cpm"))
    await rig.run_s(9.0)
    spasm = next(e for e in rig.of(SafetyEvent) if e.kind == "spasm")
    resumed = next(e for e in rig.of(StateChanged) if e.to_state is State.RUNNING
                   and e.tick > spasm.tick)  # fmt: skip
    v_t = rig_telemetry(rig)["v_t_mm_s"]
    assert np.all(v_t[spasm.tick - 200 : spasm.tick] > 0.0)  # forward along the line before
    assert np.all(np.sign(v_t[resumed.tick + 500 : resumed.tick + 1000]) == sign)
    assert not rig.of(DirectionChanged)  # a line has no direction to report
