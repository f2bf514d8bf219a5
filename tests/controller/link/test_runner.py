"""ControllerApp: the controller process wired together, in real time, against a fake backend."""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from controller.device import DEFAULT_DEVICE_PATH
from controller.fpvc import DEFAULT_PARAMS
from controller.link.client import Backoff
from controller.link.journal import Journal
from controller.link.messages import Event, Start, Stop, Summary
from controller.link.runner import ControllerApp, ControllerOptions
from controller.robot.fault_socket import inject_fault
from controller.robot.sim import SimRobot
from controller.session import SafetyConfig, SessionSpec, TrajectorySpec
from controller.states import State
from controller.trajectory import DEFAULT_LINE
from controller.view.snapshot import (
    EStop,
    Pause,
    SetDirection,
    SetMode,
    SetParams,
    SimManualForce,
    SimPatientStrength,
)
from helrr.cli import main
from tests.controller.link.fake_backend import TOKEN, FakeBackend, until

PERIOD_S = 0.01  # the machine is shared: 100 Hz keeps these real-time tests clear of overruns


def options(backend: FakeBackend, data_dir: Path, **overrides: Any) -> ControllerOptions:
    values: dict[str, Any] = {
        "device_path": DEFAULT_DEVICE_PATH, "backend_url": backend.url, "token": TOKEN,
        "data_dir": data_dir, "view_port": None, "period_s": PERIOD_S,
        "backoff": Backoff(initial_s=0.05, max_s=0.3), "seed": 3,
    }  # fmt: skip
    values.update(overrides)
    return ControllerOptions(**values)


def spec(session_id: str, duration_s: float = 1.0) -> SessionSpec:
    return SessionSpec(
        session_id=session_id, mode="motomed", trajectory=TrajectorySpec(kind="circle"),
        duration_s=duration_s, period_s=PERIOD_S,
        safety=SafetyConfig(max_missed_deadlines=20),
    )  # fmt: skip


class Running:
    """``async with Running(app)``: the app's ``run`` in a task, stopped on exit."""

    def __init__(self, app: ControllerApp) -> None:
        self.app = app
        self.task: asyncio.Task[int] | None = None
        self.status: int | None = None

    async def __aenter__(self) -> ControllerApp:
        self.task = asyncio.create_task(self.app.run())
        # Starting the view process (viser) can take a while on a loaded machine.
        await until(
            lambda: (
                self.app.client is not None
                and self.app.client.connected
                and self.app.loop.state is State.READY
            ),
            60.0,
        )
        return self.app

    async def __aexit__(self, *exc: object) -> None:
        assert self.task is not None
        self.app.request_stop()
        self.status = await asyncio.wait_for(self.task, 20.0)


@pytest.fixture
async def backend() -> AsyncIterator[FakeBackend]:
    fake = FakeBackend()
    await fake.start()
    yield fake
    await fake.stop()


def test_options_are_checked() -> None:
    base: dict[str, Any] = {
        "device_path": DEFAULT_DEVICE_PATH, "backend_url": "http://h:1", "token": "t",
        "data_dir": Path("x"),
    }  # fmt: skip
    with pytest.raises(ValueError, match="--period"):
        ControllerOptions(**base, period_s=0.5)
    with pytest.raises(ValueError, match="--view-port"):
        ControllerOptions(**base, view_port=70000)
    with pytest.raises(ValueError, match="--backend"):
        ControllerOptions(**{**base, "backend_url": "h:1"})
    with pytest.raises(ValueError, match="--watchdog"):
        ControllerOptions(**base, watchdog_s=0.001)
    with pytest.raises(ValueError, match="--spin"):
        ControllerOptions(**base, spin_s=-0.0001)
    with pytest.raises(ValueError, match="--spin"):
        ControllerOptions(**base, spin_s=0.002)  # not below the period
    with pytest.raises(ValueError, match="--cpu"):
        ControllerOptions(**base, cpu=-1)
    ControllerOptions(**base, spin_s=0.0, cpu=min(os.sched_getaffinity(0)))
    with pytest.raises(ValueError, match="--cpu"):
        ControllerOptions(**base, cpu=os.cpu_count() or 1)
    # Any CPU of the machine, also one this process keeps off (the loop pins itself there).
    ControllerOptions(**base, cpu=(os.cpu_count() or 1) - 1)


async def test_a_session_runs_with_the_virtual_patient_pedalling(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    in_task: list[bool] = []
    async with Running(app):
        assert app.patient is not None
        await backend.send(Start(request_id="r1", spec=spec("61", duration_s=2.0)))
        await until(lambda: app.loop.session_id == "61")
        patient = app.patient

        def finished() -> bool:
            in_task.append(patient.in_task)
            return "61" in backend.summaries

        await until(finished, 20.0)
    assert any(in_task)
    assert not app.patient.in_task  # the summary ended the patient's task
    summary = backend.summaries["61"].summary
    assert summary.final_state == "stopped"
    assert summary.distance_mm > 20.0  # the patient pushed the pedal along the circle
    assert summary.mav_n is not None and summary.mav_n > 5.0
    chunks = backend.chunks["61"]
    assert sorted(chunks) == list(range(summary.telemetry_chunks))
    assert backend.hellos[0].device.driver == "sim"
    assert backend.hellos[0].view_port is None


async def test_a_stop_signal_ends_the_session_as_a_shutdown_and_delivers_it_first(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    runner = Running(app)
    async with runner:
        await backend.send(Start(request_id="r1", spec=spec("62", duration_s=60.0)))
        await until(lambda: app.loop.state is State.RUNNING)
    assert runner.status == 0
    summary = backend.summaries["62"].summary
    # A shutdown is recorded as such (issue 9, part 6), never as "stopped by request".
    assert summary.reason == "safe stop: shutdown"
    safety = [e.safety for e in backend.events["62"].values() if e.safety is not None]
    assert [s.kind for s in safety] == ["shutdown"]
    assert "asked to exit" in safety[0].message
    assert backend.states("62")[-1] == "stopped"
    assert not (tmp_path / "journal" / "62").exists()  # delivered and acknowledged


async def test_a_session_left_by_a_dead_process_is_closed_and_resent(
    tmp_path: Path, backend: FakeBackend
) -> None:
    # What a killed controller leaves: journaled items of session 63, no summary.
    earlier = Journal(tmp_path / "journal")
    earlier.recover()
    earlier.start()
    app = ControllerApp(options(backend, tmp_path / "first"))
    async with Running(app):
        await backend.send(Start(request_id="r1", spec=spec("63", duration_s=60.0)))
        await until(lambda: len(backend.chunks.get("63", {})) >= 3)
        backend.acks = False
        await until(lambda: len(backend.chunks["63"]) >= 6)
        log = app.journal.sessions["63"]
        for entry in list(log.entries):
            await app.journal.load([entry])
            payload = entry.payload
            assert payload is not None
            if entry.stream == "telemetry":
                earlier.append_telemetry(payload)  # type: ignore[arg-type]
            elif isinstance(payload, Event):
                earlier.append_event(payload)
        await backend.send(Stop(request_id="r2", session_id="63"))
        backend.acks = True
    await earlier.close()
    backend.received.clear()
    backend.chunks.clear()
    backend.events.clear()
    backend.summaries.clear()

    restarted = ControllerApp(options(backend, tmp_path))
    async with Running(restarted):
        await until(lambda: "63" in backend.summaries)
    hello = backend.hellos[-1]
    assert "63" in hello.unfinished_sessions
    summary = backend.summaries["63"].summary
    assert summary.final_state == "aborted" and "restarted" in summary.reason
    assert summary.telemetry_chunks == max(backend.chunks["63"]) + 1
    restart = [e for e in backend.events["63"].values() if e.safety is not None]
    assert restart[-1].safety is not None and restart[-1].safety.kind == "controller_restart"
    assert not (tmp_path / "journal" / "63").exists()


async def test_view_requests_take_the_loops_command_path(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    async with Running(app):
        assert isinstance(app.robot, SimRobot) and app.patient is not None
        app.apply_view_request(SetMode(mode="cpm"))
        app.apply_view_request(SetDirection(direction="cw"))
        snapshot = app.snapshot()
        assert snapshot is not None
        shown = (snapshot.mode, snapshot.direction, snapshot.trajectory.kind)
        assert shown == ("cpm", "cw", "line")
        app.apply_view_request(SimPatientStrength(strength_n=90.0))
        assert app.patient.profile.strength_n == 90.0
        app.apply_view_request(SimManualForce(force_n=-40.0))
        assert app.robot.external_force_n == -40.0
        app.apply_view_request(SimManualForce(force_n=0.0))

        await backend.send(Start(request_id="r1", spec=spec("64", duration_s=60.0)))
        await until(lambda: app.loop.state is State.RUNNING)
        app.apply_view_request(SetMode(mode="cpm"))  # refused during a session (logged)
        running = app.snapshot()
        assert running is not None and running.mode == "motomed" and running.state == "running"
        faster = DEFAULT_PARAMS.model_copy(update={"f_i_n": 12.5})
        app.apply_view_request(SetParams(params=faster, by="therapist1"))
        await until(lambda: any(e.kind == "parameter_change"
                                for e in backend.events.get("64", {}).values()))  # fmt: skip
        app.apply_view_request(Pause(by="therapist1"))
        await until(lambda: app.loop.state is State.PAUSED)
        app.apply_view_request(EStop(by="therapist2"))
        await until(lambda: "64" in backend.summaries, 20.0)
    change = next(e for e in backend.events["64"].values() if e.kind == "parameter_change")
    assert change.parameter_change is not None
    assert change.parameter_change.source == "viser"
    # The signed-in user the proxy named reaches the record (the backend stores changed_by_id).
    assert change.parameter_change.changed_by == "therapist1"
    assert change.parameter_change.after == faster
    # So do the halts: each state change names who pressed the control.
    states = {e.state: e.by for e in backend.events["64"].values() if e.kind == "state"}
    assert states["paused"] == "therapist1" and states["estop"] == "therapist2"
    assert states["running"] is None  # the backend's start named nobody
    assert backend.summaries["64"].summary.final_state == "estop"
    assert isinstance(backend.summaries["64"], Summary)


@pytest.mark.slow
async def test_the_view_process_is_fed_snapshots_and_announced_in_hello(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path, view_port=0))
    async with Running(app):
        assert app.view is not None
        await until(lambda: app.view is not None and app.view.stats.drawn > 3, 20.0)
        assert backend.hellos[0].view_port == app.view.port
    assert app.view.pid is None  # stopped with the app


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ([], "give --robot-token-file or set HELRR_ROBOT_TOKEN"),
        (["--robot-token-file", "{tmp}/missing"], "--robot-token-file: cannot read"),
        (["--robot-token-file", "{tmp}/empty"], "is empty"),
        (["--robot-token-file", "{tmp}/token", "--link-hold", "0"], "--link-hold"),
        (["--robot-token-file", "{tmp}/token", "--period", "0.5"], "--period"),
        (["--robot-token-file", "{tmp}/token", "--spin", "0.002"], "--spin"),
        (["--robot-token-file", "{tmp}/token", "--cpu", "4096"], "--cpu"),
    ],
)
def test_the_command_line_refuses_bad_input_in_one_line(
    tmp_path: Path,
    arguments: list[str],
    message: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("HELRR_ROBOT_TOKEN", raising=False)
    (tmp_path / "empty").write_text("  \n")
    (tmp_path / "token").write_text(TOKEN + "\n")
    argv = ["controller", "--device", str(DEFAULT_DEVICE_PATH), "--backend", "http://h:1",
            "--no-view", *(a.format(tmp=tmp_path) for a in arguments)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


def test_an_unusable_data_directory_ends_the_command_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "token").write_text(TOKEN)
    (tmp_path / "a-file").write_text("")
    argv = ["controller", "--device", str(DEFAULT_DEVICE_PATH), "--backend", "http://h:1",
            "--robot-token-file", str(tmp_path / "token"), "--no-view", "--no-realtime",
            "--data-dir", str(tmp_path / "a-file" / "data")]  # fmt: skip
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("helrr controller: error: journal directory")
    assert not any("Traceback" in line for line in err)


def test_the_real_time_options_reach_the_clock_and_the_collector(tmp_path: Path) -> None:
    base: dict[str, Any] = {
        "device_path": DEFAULT_DEVICE_PATH, "backend_url": "http://h:1", "token": "t",
        "data_dir": tmp_path, "view_port": None,
    }  # fmt: skip
    app = ControllerApp(ControllerOptions(**base, realtime=True, spin_s=0.0003))
    try:
        assert app.clock.spin_s == 0.0003
        assert app.tick_gc is not None and app.clock.between_ticks is app.tick_gc
    finally:
        app.clock.close()
    plain = ControllerApp(ControllerOptions(**base, realtime=False))
    try:
        assert plain.tick_gc is None and plain.clock.between_ticks is None
    finally:
        plain.clock.close()

def cpm_spec(session_id: str, duration_s: float = 60.0) -> SessionSpec:
    return SessionSpec(
        session_id=session_id, mode="cpm", trajectory=TrajectorySpec(kind="line"),
        duration_s=duration_s, period_s=PERIOD_S,
        safety=SafetyConfig(max_missed_deadlines=20),
    )  # fmt: skip


async def test_the_view_names_the_sessions_real_mode_during_and_after_it(
    tmp_path: Path, backend: FakeBackend
) -> None:
    app = ControllerApp(options(backend, tmp_path))
    async with Running(app):
        # On the line's start: the session runs (without an approach phase a CPM session
        # started at the circle faults at once on its trajectory error, issue 9 part 2).
        assert isinstance(app.robot, SimRobot)
        app.robot.place(DEFAULT_LINE.point_at(0.0))
        await backend.send(Start(request_id="c1", spec=cpm_spec("71")))
        await until(lambda: app.loop.state is State.RUNNING)
        running = app.snapshot()
        assert running is not None
        assert (running.mode, running.trajectory.kind) == ("cpm", "line")
        app.apply_view_request(EStop())
        await until(lambda: "71" in backend.summaries, 20.0)
        # After the session the view keeps naming the CPM mode it ran, not the default MOTomed.
        after = app.snapshot()
        assert after is not None and after.mode == "cpm"


async def test_sim_faults_are_injected_through_the_debug_socket(
    tmp_path: Path, backend: FakeBackend
) -> None:
    path = tmp_path / "faults.sock"
    app = ControllerApp(options(backend, tmp_path / "data", sim_fault_socket=path))
    async with Running(app):
        assert path.stat().st_mode & 0o077 == 0  # the controller's user only
        refused = await asyncio.to_thread(inject_fault, path, {"kind": "melt"})
        assert refused["ok"] is False and "unknown fault kind 'melt'" in refused["error"]
        bad = await asyncio.to_thread(inject_fault, path, {"kind": "drive_fault", "actuator": 9})
        assert bad["ok"] is False and "actuator" in bad["error"]
        answer = await asyncio.to_thread(
            inject_fault, path, {"kind": "drive_fault", "duration_s": 0.3}
        )
        assert answer["ok"] is True and answer["end_s"] > answer["start_s"]
        await until(lambda: app.loop.state is State.FAULT, 10.0)
        await asyncio.sleep(0.4)  # the fault's window ends; a reset then clears the latch
        app.loop.reset(by="test")
        await until(lambda: app.loop.state is State.READY, 20.0)
    assert not path.exists()  # removed with the app


def test_the_fault_socket_is_refused_for_a_real_robot(tmp_path: Path) -> None:
    modbus = DEFAULT_DEVICE_PATH.with_name("helrr-modbus.toml")
    real = ControllerOptions(
        device_path=modbus, backend_url="http://127.0.0.1:1", token=TOKEN,
        data_dir=tmp_path, view_port=None, sim_fault_socket=tmp_path / "f.sock",
        uncalibrated=True,
    )  # fmt: skip
    with pytest.raises(ValueError, match="--sim-fault-socket is for the simulator only"):
        ControllerApp(real)
