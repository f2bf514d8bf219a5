"""End to end: ``helrr serve`` and ``helrr controller`` as separate processes, driven through the
API like the web UI drives them, with the backend and the controller killed mid-session."""

from __future__ import annotations

import datetime as dt
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.backend.conftest import PostgresSchemas, postgres_base_url
from tests.e2e.processes import (
    PERIOD_S,
    Api,
    BackendProcess,
    ControllerProcess,
    ViserBrowser,
    changes_from,
    check_features,
    check_stored_whole,
    free_port,
    wait_for,
)

pytestmark = pytest.mark.slow


@dataclass(frozen=True)
class Prepared:
    """A migrated SQLite database with the therapist and the robot, to copy per test."""

    path: Path
    robot_token: str
    robot_id: int

    def copy_to(self, directory: Path) -> str:
        directory.mkdir(parents=True, exist_ok=True)
        for suffix in ("", "-wal", "-shm"):
            source = self.path.with_name(self.path.name + suffix)
            if source.exists():
                shutil.copy(source, directory / (source.name))
        return f"sqlite:///{directory / self.path.name}"


@pytest.fixture(scope="module")
def prepared(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    directory = tmp_path_factory.mktemp("template")
    backend = BackendProcess(directory, f"sqlite:///{directory / 'helrr.db'}")
    backend.prepare()
    return Prepared(directory / "helrr.db", backend.robot_token, backend.robot_id)


class System:
    """A backend, the simulated robot's controller, and a signed-in API client."""

    def __init__(self, directory: Path, database: str | Prepared, *, grace_s: float = 20.0,
                 view_port: int | None = None) -> None:  # fmt: skip
        url = database.copy_to(directory / "db") if isinstance(database, Prepared) else database
        self.backend = BackendProcess(directory / "backend", url, grace_s=grace_s)
        if isinstance(database, Prepared):
            self.backend.adopt(database.robot_token, database.robot_id)
        else:
            self.backend.prepare()
        self.backend.start()
        self.controller = ControllerProcess(directory / "controller", self.backend,
                                            view_port=view_port)  # fmt: skip
        self.controller.start()
        self.api = Api(self.backend)
        self.api.wait_robot("ready")

    def close(self) -> None:
        self.api.close()
        self.controller.stop()
        self.backend.stop()

    def logs(self) -> str:
        return (f"--- controller ---\n{self.controller.log()[-6000:]}\n--- backend ---\n"
                f"{self.backend.log_path.read_text(errors='replace')[-6000:]}")  # fmt: skip


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database(request: pytest.FixtureRequest, prepared: Prepared) -> Iterator[str | Prepared]:
    if request.param == "sqlite":
        yield prepared
        return
    base = postgres_base_url()
    if base is None:
        pytest.skip("HELRR_TEST_POSTGRES_URL is not set")
    schemas = PostgresSchemas(base)
    try:
        yield schemas.create()
    finally:
        schemas.drop_all()


def test_a_short_session_is_stored_whole_and_its_summary_matches_the_telemetry(
    tmp_path: Path, database: str | Prepared
) -> None:
    system = System(tmp_path, database)
    try:
        api = system.api
        session_id = api.plan_session("E2E-001")
        started = api.command(session_id, "start")
        assert started["robot_state"] == "running"
        assert started["session"]["status"] == "running"
        # The approach from the rest position to the circle's top first (~5 s at 30 mm/s),
        # with the patient at rest; then it pedals.
        api.wait_phase("active")
        time.sleep(3.0)
        stopped = api.command(session_id, "stop")
        assert stopped["robot_state"] == "stopped"
        report, columns = check_stored_whole(api, session_id)
        check_features(report, columns)
        assert report["final_state"] == "stopped" and report["reason"] == "stopped by request"
        assert report["n_samples"] * PERIOD_S >= 2.5 + report["approach_s"]
        assert report["mav_n"] > 5.0  # the virtual patient pedalled
        assert api.session(session_id)["status"] == "completed"
        states = api.call("GET", f"/sessions/{session_id}/safety-events")
        assert states["count"] == 0
    except BaseException:
        print(system.logs())
        raise
    finally:
        system.close()


def test_killing_and_restarting_the_backend_mid_session_loses_no_sample(
    tmp_path: Path, prepared: Prepared
) -> None:
    system = System(tmp_path, prepared)
    try:
        api = system.api
        session_id = api.plan_session("E2E-002")
        api.command(session_id, "start")
        api.wait_phase("active")  # past the approach, so the features have samples
        time.sleep(2.0)
        system.backend.kill()
        time.sleep(1.5)  # the controller runs on alone: controlled stop, hold, journal
        system.backend.start()
        api.wait_robot("paused", timeout_s=60.0)  # it came back and holds: no resume by itself
        wait_for(lambda: api.session(session_id)["status"] == "paused", 30.0, "status paused")
        events = api.call("GET", f"/sessions/{session_id}/safety-events")
        assert [e["kind"] for e in events["items"]] == ["link_lost"]
        api.command(session_id, "resume")
        time.sleep(1.5)
        api.command(session_id, "stop")
        report, columns = check_stored_whole(api, session_id)
        check_features(report, columns)
        assert report["n_samples"] * PERIOD_S >= 4.0
        states = columns["state"]
        assert {2.0, 3.0} <= set(states.tolist())  # running, then paused while offline
    except BaseException:
        print(system.logs())
        raise
    finally:
        system.close()


def test_killing_the_controller_leaves_the_session_aborted_with_its_telemetry(
    tmp_path: Path, prepared: Prepared
) -> None:
    system = System(tmp_path, prepared, grace_s=2.0)
    try:
        api = system.api
        session_id = api.plan_session("E2E-003")
        api.command(session_id, "start")
        started = time.monotonic()
        time.sleep(2.5)
        system.controller.kill()
        killed_after_s = time.monotonic() - started
        wait_for(lambda: api.session(session_id)["status"] == "aborted", 30.0, "status aborted")
        row = api.session(session_id)
        assert row["ended_at"] is not None
        assert api.robot_link()["online"] is False  # the controller, and its robot, are gone
        verify = api.verify(session_id)
        assert verify["n_gaps"] == 0 and verify["corrupt_chunks"] == []
        assert verify["first_tick"] == 0 and verify["n_samples"] == verify["last_tick"] + 1
        # Telemetry up to the kill: at most the chunk being filled and the one in flight lost.
        stored_s = (verify["last_tick"] + 1) * PERIOD_S
        assert killed_after_s - 1.0 <= stored_s <= killed_after_s + 0.1
        assert row["telemetry_complete"] is True and row["checksum"] == verify["checksum"]
    except BaseException:
        print(system.logs())
        raise
    finally:
        system.close()


def test_live_parameter_changes_from_the_api_and_the_viser_gui_reach_the_loop(
    tmp_path: Path, prepared: Prepared
) -> None:
    view_port = free_port()
    system = System(tmp_path, prepared, view_port=view_port)
    try:
        api = system.api
        assert api.robot_link()["view_available"] is True
        session_id = api.plan_session("E2E-004")
        api.command(session_id, "start")
        time.sleep(0.5)

        browser = ViserBrowser(view_port)
        try:
            slider = browser.find("F_i (N)", "GuiSliderMessage")
            apply = browser.find("Apply parameters", "GuiButtonMessage")
            browser.set(slider, 14.0)
            time.sleep(0.3)  # the slider edit alone sends nothing
            sent_viser = dt.datetime.now()
            browser.set(apply, True)
            wait_for(lambda: changes_from(api, session_id, "viser"), 20.0, "the viser change")
        finally:
            browser.close()
        viser = changes_from(api, session_id, "viser")[0]
        assert (viser["before"]["f_i_n"], viser["after"]["f_i_n"]) == (10.0, 14.0)
        applied = system.controller.log_times(rf"session {session_id}: parameters changed")
        assert len(applied) == 1, system.controller.log()[-3000:]
        viser_latency_s = (applied[0] - sent_viser).total_seconds()
        print(f"viser parameter change reached the loop in {viser_latency_s * 1e3:.0f} ms")
        assert 0.0 <= viser_latency_s < 0.1

        sent_api = dt.datetime.now()
        api.call("POST", f"/sessions/{session_id}/parameters", json={"params": {"f_i_n": 12.0}})
        pattern = rf"session {session_id}: parameters changed"
        wait_for(lambda: len(system.controller.log_times(pattern)) == 2, 10.0,
                 "the API's parameter change reaching the controller over the link")  # fmt: skip
        applied = system.controller.log_times(pattern)
        api_latency_s = (applied[1] - sent_api).total_seconds()
        print(f"API parameter change reached the loop in {api_latency_s * 1e3:.0f} ms")
        assert 0.0 <= api_latency_s < 0.1

        def api_change() -> list[dict[str, Any]]:
            return [c for c in changes_from(api, session_id, "web") if c["tick"] > viser["tick"]]

        web = wait_for(api_change, 10.0, "the API change recorded")
        assert (web[-1]["before"]["f_i_n"], web[-1]["after"]["f_i_n"]) == (14.0, 12.0)
        api.command(session_id, "stop")
        report = api.summary(session_id)["summary"]
        assert report["final_state"] == "stopped"
    except BaseException:
        print(system.logs())
        raise
    finally:
        system.close()
