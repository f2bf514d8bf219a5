"""End to end on CANopen: ``helrr controller`` driving three CiA 402 drives and a force node
simulated by ``helrr robot drive-sim`` in a process of its own, run from the backend like a
therapist's session.

The bus between the processes is this project's shared-memory CAN bus
(``interface = "helrr_shm"``, ``controller.robot.can_shm``; this kernel has no ``vcan``): SYNC,
PDO, SDO, NMT, heartbeat and EMCY frames really cross processes, through a file in /dev/shm that
both map. Each run takes a bus of its own so that parallel runs do not share one. Driving
hardware is a change of the device file's ``[canopen]`` bus keys (socketcan, can0), not of code.

The session is the form's (MOTomed from the rest position, through the approach) but for a
shorter active time. ``HELRR_CANOPEN_E2E_STRICT=1`` runs it as the form does, at 500 Hz with every
default safety threshold and the device file's own heartbeat and RPDO-timeout budgets, the loop
pinned to CPU 0 and the drive simulator to CPU 1 as on a robot PC (docs/hardware.md, "Timing"):
it passed when the machine's hypervisor left its CPUs alone and fails on a sample of 3 periods
when it takes them for milliseconds (its steal time rises; see docs/hardware.md, "Figures").
The default, for a shared test machine, is the other end-to-end tests' 10 ms with the timing
thresholds widened (``stale_periods`` 50, ``max_missed_deadlines`` 1000, ``frozen_force_s``,
``runaway_s`` and ``stall_s`` 0.5; a heartbeat budget of 25 × 20 ms and an RPDO timeout of 250
periods); ``HELRR_CANOPEN_E2E_WIDEN=0`` runs those 10 ms with every default threshold.
The strict run uses the shared-memory bus; the widened default still python-can's UDP bridge
(~60 µs of Python per frame and ~6 ms socket stalls every 100 ms here, which the widened
thresholds absorb), on which it has passed CI for sessions (see ``TRANSPORT``);
``HELRR_CANOPEN_E2E_TRANSPORT`` chooses either.
``HELRR_CANOPEN_E2E_SIM_ARGS`` passes options to ``helrr robot drive-sim``;
``HELRR_CANOPEN_E2E_ACTIVE_S=600`` runs the form's whole 10 minutes. The test asserts the
exchange's semantics; ``bench/bench_canopen.py`` measures the latencies.
"""

from __future__ import annotations

import os
import random
import subprocess
from pathlib import Path

import pytest

from backend.link.worker import die_with_parent
from controller.device import DEVICES_DIR, load_device
from tests.e2e.processes import (
    HELRR,
    Api,
    BackendProcess,
    ControllerProcess,
    _stop,
    check_features,
    check_stored_whole,
    wait_for,
)
from tests.e2e.processes import PERIOD_S as E2E_PERIOD_S

pytestmark = pytest.mark.slow

ACTIVE_S = float(os.environ.get("HELRR_CANOPEN_E2E_ACTIVE_S", "10"))

STRICT = os.environ.get("HELRR_CANOPEN_E2E_STRICT") == "1"
WIDEN = not STRICT and os.environ.get("HELRR_CANOPEN_E2E_WIDEN") != "0"
PERIOD_S = 0.002 if STRICT else E2E_PERIOD_S
# The widened default keeps the UDP bridge it has passed CI on for sessions: on the shared-memory
# bus one CI run (fresh clone of cca4204) latched a frozen-force fault before arming (the force
# reading unchanged for the idle 0.1 s), not yet explained; the strict run is the shared-memory one.
TRANSPORT = os.environ.get(
    "HELRR_CANOPEN_E2E_TRANSPORT", "helrr_shm" if STRICT else "udp_multicast"
)
RELAXED: dict[str, float] = {
    "stale_periods": 50.0,
    "max_missed_deadlines": 1000,
    "frozen_force_s": 0.5,
    "runaway_s": 0.5,
    "stall_s": 0.5,
}
TIMING: dict[str, float] = RELAXED if WIDEN else {}
TIMING_ARGS: tuple[str, ...] = (
    "--stale-periods", "50", "--max-missed-deadlines", "1000") if WIDEN else ()  # fmt: skip
# The two real-time processes on CPUs of their own where there are two (a robot PC's layout:
# docs/hardware.md, "Timing"); the backend and everything else keep every CPU.
TWO_CPUS = len(os.sched_getaffinity(0)) >= 2
LOOP_CPU: tuple[str, ...] = ("--cpu", "0") if STRICT and TWO_CPUS else ()
SIM_CPU: tuple[str, ...] = ("--cpu", "1") if STRICT and TWO_CPUS else ()
SIM_ARGS: tuple[str, ...] = (*SIM_CPU, *os.environ.get("HELRR_CANOPEN_E2E_SIM_ARGS", "").split())


def canopen_device_file(directory: Path) -> Path:
    """The shipped CANopen device file on a bus of this run's own (``TRANSPORT``)."""
    text = (DEVICES_DIR / "helrr-canopen.toml").read_text(encoding="utf-8")
    text = text.replace('interface = "socketcan"', f'interface = "{TRANSPORT}"', 1)
    if TRANSPORT == "udp_multicast":
        group = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}"
        text = text.replace('channel = "can0"', f'channel = "{group}"', 1)
        text += f"\n[canopen.bus]\nport = {random.randint(20000, 60000)}\nfd = false\n"
    else:
        channel = f"e2e-{os.getpid()}-{random.getrandbits(32):08x}"
        text = text.replace('channel = "can0"', f'channel = "{channel}"', 1)
    if WIDEN:
        text = text.replace("heartbeat_misses = 3 ", "heartbeat_misses = 25 ", 1)
        text = text.replace("sync_loss_periods = 25 ", "sync_loss_periods = 250 ", 1)
    path = directory / f"helrr-canopen-{TRANSPORT}.toml"
    path.write_text(text, encoding="utf-8")
    device = load_device(path)
    assert device.canopen is not None and device.canopen.interface == TRANSPORT
    assert not WIDEN or (device.canopen.heartbeat_misses, device.canopen.sync_loss_periods) == (
        25,
        250,
    )
    return path


class DriveSimProcess:
    """``helrr robot drive-sim``: dies with the test process (parent-death signal)."""

    def __init__(self, directory: Path, device: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.ready_file = directory / "ready"
        self.log_path = directory / "drive_sim.log"
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            [HELRR, "robot", "drive-sim", "--device", str(device), "--task", "motomed",
             "--ready-file", str(self.ready_file), *SIM_ARGS],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=die_with_parent,  # noqa: PLW1509 - one prctl call before exec
        )  # fmt: skip
        log.close()

        def ready() -> bool:
            if self.process.poll() is not None:
                raise RuntimeError(f"drive-sim exited: {self.log_path.read_text()[-2000:]}")
            return self.ready_file.exists()

        wait_for(ready, 30.0, "the drive simulator is on the bus")

    def stop(self) -> None:
        _stop(self.process)


def test_a_default_session_runs_on_the_simulated_canopen_bus(tmp_path: Path) -> None:
    device = canopen_device_file(tmp_path)
    drive_sim = DriveSimProcess(tmp_path / "drive_sim", device)
    backend = BackendProcess(tmp_path / "backend", f"sqlite:///{tmp_path / 'helrr.db'}")
    controller: ControllerProcess | None = None
    api: Api | None = None
    try:
        backend.prepare()
        backend.start()
        controller = ControllerProcess(
            tmp_path / "controller", backend, device=device,
            # Commissioning is tested on its own (tests/controller/test_commission.py).
            extra=("--period", str(PERIOD_S), *TIMING_ARGS, *LOOP_CPU, "--uncalibrated"),
        )  # fmt: skip
        controller.start()
        api = Api(backend)
        api.wait_robot("ready")
        robot = api.call("GET", f"/robots/{backend.robot_id}")
        assert robot["device"]["driver"] == "canopen"
        # The form's defaults but a shorter active time: MOTomed on the circle, from the rest
        # position (the circle's centre) through the approach, the default safety thresholds
        # (but the two timing ones, see the module text).
        session_id = api.plan_session("E2E-CO1", period_s=PERIOD_S, duration_s=ACTIVE_S,
                                      safety=dict(TIMING))  # fmt: skip
        assert api.command(session_id, "start")["robot_state"] == "running"
        wait_for(lambda: api.session(session_id)["status"] != "running", ACTIVE_S + 80.0,  # type: ignore[union-attr]
                 "the session ends by itself")  # fmt: skip
        summary = api.summary(session_id)
        assert summary["status"] == "completed", summary
        events = api.call("GET", f"/sessions/{session_id}/safety-events")
        assert events["count"] == 0, events
        report, columns = check_stored_whole(api, session_id)
        check_features(report, columns, PERIOD_S)
        assert report["final_state"] == "stopped"
        assert report["n_samples"] * PERIOD_S >= ACTIVE_S + report["approach_s"] - 0.1
        assert report["mav_n"] > 5.0  # the simulator's patient pedalled, the loop followed
        assert report["cycles"] >= 1
    except BaseException:
        if controller is not None:
            print(controller.log()[-8000:])
        print(drive_sim.log_path.read_text(errors="replace")[-3000:])
        raise
    finally:
        if api is not None:
            api.close()
        if controller is not None:
            controller.stop()
        backend.stop()
        drive_sim.stop()
