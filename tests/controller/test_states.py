from __future__ import annotations

import logging

import pytest

from controller.states import (
    FROM_ANY,
    PHASE_CODES,
    STATE_CODES,
    TRANSITIONS,
    Phase,
    ProgramPhases,
    State,
    StateMachine,
    Transition,
    TransitionError,
    Trigger,
)
from controller.telemetry import COLUMN_NAMES


def test_codes_are_unique_u8_and_cover_every_state() -> None:
    assert set(STATE_CODES) == {s.value for s in State}
    assert len(set(STATE_CODES.values())) == len(STATE_CODES)
    assert all(0 <= code <= 255 for code in STATE_CODES.values())
    assert dict(PHASE_CODES) == {
        "warmup": 0, "active": 1, "cooldown": 2, "approach": 3, "passive": 4, "assisted": 5,
    }  # fmt: skip
    assert "state" in COLUMN_NAMES and "phase" in COLUMN_NAMES


def test_normal_session_path() -> None:
    machine = StateMachine()
    path = [
        (Trigger.ARM, State.READY),
        (Trigger.START, State.RUNNING),
        (Trigger.PAUSE, State.PAUSED),
        (Trigger.RESUME, State.RUNNING),
        (Trigger.STOP, State.STOPPED),
        (Trigger.START, State.RUNNING),
        (Trigger.PAUSE, State.PAUSED),
        (Trigger.STOP, State.STOPPED),
        (Trigger.RESET, State.IDLE),
    ]
    for tick, (trigger, expected) in enumerate(path):
        transition = machine.fire(trigger, tick=tick)
        assert transition is not None
        assert transition.to_state is expected
        assert transition.tick == tick
        assert machine.state is expected


@pytest.mark.parametrize("state", list(State))
def test_fault_and_estop_reachable_from_every_state(state: State) -> None:
    machine = StateMachine(initial=state)
    transition = machine.fire(Trigger.ESTOP, tick=1, reason="button")
    if state is State.ESTOP:
        assert transition is None
    else:
        assert transition == Transition(state, State.ESTOP, Trigger.ESTOP, 1, "button")
    assert machine.latched

    machine = StateMachine(initial=state)
    transition = machine.fire(Trigger.FAULT, tick=2)
    if state in (State.FAULT, State.ESTOP):
        assert transition is None
        assert machine.state is state
    else:
        assert transition is not None and machine.state is State.FAULT


@pytest.mark.parametrize("latched", [State.FAULT, State.ESTOP])
def test_latched_states_only_leave_by_reset(latched: State) -> None:
    machine = StateMachine(initial=latched)
    for trigger in (Trigger.ARM, Trigger.START, Trigger.RESUME, Trigger.PAUSE, Trigger.STOP):
        with pytest.raises(TransitionError, match=f"in state {latched.value}"):
            machine.fire(trigger, tick=0)
        assert machine.state is latched
    assert machine.fire(Trigger.RESET, tick=3) is not None
    assert machine.state is State.IDLE
    assert not machine.latched


def test_invalid_transition_names_trigger_state_and_alternatives() -> None:
    machine = StateMachine()
    with pytest.raises(TransitionError) as info:
        machine.fire(Trigger.START, tick=0)
    message = str(info.value)
    assert "cannot start in state idle" in message
    assert "arm" in message and "estop" in message
    assert not machine.can_fire(Trigger.START)
    assert machine.can_fire(Trigger.ARM)
    assert isinstance(info.value, ValueError)


def test_table_is_consistent() -> None:
    for (source, trigger), target in TRANSITIONS.items():
        assert trigger not in FROM_ANY
        assert source is not target
    reachable = {State.IDLE} | set(TRANSITIONS.values()) | {r.target for r in FROM_ANY.values()}
    assert reachable == set(State)


def test_ticks_counted_per_state_and_reset_on_entry() -> None:
    machine = StateMachine()
    for _ in range(3):
        machine.tick()
    machine.fire(Trigger.ARM, tick=3)
    machine.tick()
    assert machine.ticks_in_state == 1
    assert machine.ticks_by_state[State.IDLE] == 3
    assert machine.ticks_by_state[State.READY] == 1


def test_entry_and_exit_logged_and_listeners_called(caplog: pytest.LogCaptureFixture) -> None:
    machine = StateMachine()
    seen: list[Transition] = []
    machine.add_listener(seen.append)
    with caplog.at_level(logging.INFO, logger="controller.states"):
        machine.fire(Trigger.ARM, tick=7, reason="robot enabled")
    assert "exit idle" in caplog.text and "enter ready" in caplog.text
    assert "robot enabled" in caplog.text
    assert seen == [Transition(State.IDLE, State.READY, Trigger.ARM, 7, "robot enabled")]


def run_program(program: ProgramPhases, cycles_at: dict[int, int], max_ticks: int) -> list[Phase]:
    """The phase of every running tick until the program is done."""
    phases = []
    cycles = 0
    for tick in range(max_ticks):
        cycles = cycles_at.get(tick, cycles)
        program.step(cycles)
        if program.done:
            break
        phases.append(program.phase)
    return phases


def test_program_runs_warmup_active_cooldown_for_their_ticks() -> None:
    program = ProgramPhases(warmup_ticks=3, active_ticks=4, cycle_target=None, cooldown_ticks=2)
    phases = run_program(program, {}, 100)
    assert phases == [Phase.WARMUP] * 3 + [Phase.ACTIVE] * 4 + [Phase.COOLDOWN] * 2
    assert program.done
    assert program.step(0) is None


def test_program_skips_empty_passive_phases() -> None:
    program = ProgramPhases(warmup_ticks=0, active_ticks=2, cycle_target=None, cooldown_ticks=0)
    assert run_program(program, {}, 10) == [Phase.ACTIVE] * 2
    assert program.done


def test_cycle_target_ends_active_phase_first() -> None:
    program = ProgramPhases(warmup_ticks=0, active_ticks=1000, cycle_target=2, cooldown_ticks=1)
    # The second cycle completes during tick 9: tick 10 is the first of the cool-down.
    phases = run_program(program, {5: 1, 10: 2}, 100)
    assert phases == [Phase.ACTIVE] * 10 + [Phase.COOLDOWN]


def test_step_reports_phase_changes() -> None:
    program = ProgramPhases(warmup_ticks=1, active_ticks=None, cycle_target=1, cooldown_ticks=1)
    assert program.phase is Phase.WARMUP
    assert program.step(0) is None
    assert program.step(0) is Phase.ACTIVE
    assert program.step(0) is None
    assert program.step(1) is Phase.COOLDOWN
    assert program.phase_code == 2
    assert program.step(1) is None
    assert program.done


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"active_ticks": None, "cycle_target": None}, "duration or a cycle target"),
        ({"warmup_ticks": -1}, "warmup_ticks"),
        ({"active_ticks": 0}, "active_ticks"),
        ({"cycle_target": 0}, "cycle_target"),
    ],
)
def test_program_rejects_bad_lengths(kwargs: dict[str, int | None], match: str) -> None:
    base: dict[str, int | None] = {
        "warmup_ticks": 0,
        "active_ticks": 10,
        "cycle_target": None,
        "cooldown_ticks": 0,
    }
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ProgramPhases(**base)  # type: ignore[arg-type]
