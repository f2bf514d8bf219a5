"""End to end on the fieldbus: ``helrr controller`` driving the Modbus device simulator (a separate
process serving the register map from SimRobot and its virtual patient), run from the backend.

Driving a physical robot is a change of the device file, not of code: the device file here is
the shipped ``helrr-modbus.toml`` with only the address pointed at the simulator.

Timing: by default the session runs at the e2e suite's 10 ms with widened timing thresholds
(``--max-missed-deadlines 200 --stale-periods 10``, a 50 ms request timeout), for a shared test
machine. ``HELRR_MODBUS_E2E_STRICT=1`` runs it with every default safety threshold and the
device file's own request timeout, the loop pinned to CPU 0 and the device simulator (SCHED_FIFO
one below the loop) to CPU 1, asserting no safety event at all, at 500 Hz or at
``HELRR_MODBUS_E2E_PERIOD_S`` (0.005: 200 Hz, which held in every run while the machine's
hypervisor left its CPUs alone; docs/register-map.md). ``bench/bench_modbus.py --session 20
--pin`` is the same set-up without the backend.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

from controller.device import DEVICES_DIR, load_device
from tests.e2e.processes import (
    FEATURES,
    Api,
    BackendProcess,
    ControllerProcess,
    DeviceSimProcess,
    check_stored_whole,
    recompute_summary,
)
from tests.e2e.processes import PERIOD_S as E2E_PERIOD_S

pytestmark = pytest.mark.slow

STRICT = os.environ.get("HELRR_MODBUS_E2E_STRICT") == "1"
PERIOD_S = float(os.environ.get("HELRR_MODBUS_E2E_PERIOD_S", "0.002")) if STRICT else E2E_PERIOD_S
PIN = STRICT and len(os.sched_getaffinity(0)) >= 2
TIMING: dict[str, float] = {} if STRICT else {"max_missed_deadlines": 200, "stale_periods": 10.0}
TIMING_ARGS: tuple[str, ...] = (
    ("--period", str(PERIOD_S), *(("--cpu", "0") if PIN else ())) if STRICT
    else ("--max-missed-deadlines", "200", "--stale-periods", "10")
)  # fmt: skip


def modbus_device_file(directory: Path, port: int) -> Path:
    """The shipped Modbus device file, pointed at 127.0.0.1:``port``. The per-request timeout
    is widened from the 3 ms a robot PC on its own network keeps: this machine is shared by
    several test runs, and the simulator is a Python process competing for the same cores."""
    text = (DEVICES_DIR / "helrr-modbus.toml").read_text(encoding="utf-8")
    text = re.sub(r'(?m)^host = "[^"]*"', 'host = "127.0.0.1"', text)
    text = re.sub(r"(?m)^port = \d+", f"port = {port}", text)
    if not STRICT:
        text = re.sub(r"(?m)^timeout_s = [0-9.]+", "timeout_s = 0.05", text)
    path = directory / "helrr-modbus-sim.toml"
    path.write_text(text, encoding="utf-8")
    device = load_device(path)
    assert device.driver == "modbus" and device.driver_options["port"] == port
    return path


def test_the_controller_runs_a_session_on_the_modbus_device_simulator(tmp_path: Path) -> None:
    device_sim = DeviceSimProcess(tmp_path / "device_sim", task="motomed")
    if PIN:  # the simulator's one thread; it runs SCHED_FIFO 49 by default
        os.sched_setaffinity(device_sim.process.pid, {1})
    backend = BackendProcess(tmp_path / "backend", f"sqlite:///{tmp_path / 'helrr.db'}")
    controller: ControllerProcess | None = None
    api: Api | None = None
    try:
        backend.prepare()
        backend.start()
        # Deadlines and staleness at this load belong to bench/, not to this test.
        controller = ControllerProcess(
            tmp_path / "controller", backend, device=modbus_device_file(tmp_path, device_sim.port),
            # Commissioning is tested on its own (tests/controller/test_commission.py).
            extra=(*TIMING_ARGS, "--uncalibrated"),
        )  # fmt: skip
        controller.start()
        api = Api(backend)
        api.wait_robot("ready")
        robot = api.call("GET", f"/robots/{backend.robot_id}")
        assert robot["device"]["driver"] == "modbus"
        # The simulator's patient pedals from the moment the simulator starts; held still until
        # the session begins, it pushes with its whole strength (~150 N): above the default
        # spasm threshold, so this session sets a higher one (still below the 250 N cap).
        session_id = api.plan_session(
            "E2E-MB1", period_s=PERIOD_S, safety={**TIMING, "spasm_threshold_n": 200.0}
        )
        assert api.command(session_id, "start")["robot_state"] == "running"
        time.sleep(3.0)
        assert api.command(session_id, "stop")["robot_state"] == "stopped"
        summary = api.summary(session_id)
        report, columns = check_stored_whole(api, session_id)
        recomputed = recompute_summary(columns)
        # recompute_summary counts time in the suite's period; this run's is PERIOD_S.
        recomputed["mean_speed_mm_s"] *= E2E_PERIOD_S / PERIOD_S
        for name in (*FEATURES, "distance_mm", "rms_error_mm", "mean_speed_mm_s"):
            assert report[name] == pytest.approx(recomputed[name], rel=1e-9), name
        assert (report["zc"], report["cycles"]) == (recomputed["zc"], recomputed["cycles"])
        assert report["final_state"] == "stopped"
        assert report["n_samples"] * PERIOD_S >= 2.5
        assert report["distance_mm"] > 20.0  # the device's patient moved the pedal, we followed
        assert summary["status"] == "completed"
        if STRICT:
            events = api.call("GET", f"/sessions/{session_id}/safety-events")
            assert events["count"] == 0, events
    except BaseException:
        if controller is not None:
            print(controller.log()[-6000:])
        print(device_sim.log_path.read_text(errors="replace")[-3000:])
        raise
    finally:
        if api is not None:
            api.close()
        if controller is not None:
            controller.stop()
        backend.stop()
        device_sim.stop()
