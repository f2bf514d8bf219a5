"""``ControllerApp``: one robot's controller process, wired from its device file to the backend.

device file → ``make_robot`` (the simulator with a virtual patient, or the fieldbus driver) →
``RealClock`` → ``ControlLoop`` (with its watchdog thread) → journal → ``LinkClient`` → the
optional viser view in its own process (``ViewProcess``). All of it runs on one asyncio event
loop; the control loop's ticks never wait for anything but the robot: the link, the journal's
disk writes (a thread) and the view (a process) sit behind bounded queues.

GUI requests from the view take the same command path as the web UI's, applied here rather
than relayed through the backend: the view has no authentication and no network reach of its
own (it binds 127.0.0.1; browsers get to it only through the backend's authenticated proxy),
so a request coming out of it is as trusted as the proxy that let the user in. It goes to the
same ``ControlLoop`` methods a link command goes to, validated the same way, applied at a tick
boundary, and its effect is reported the same way: a parameter change as a ``parameter_change``
event with source ``"viser"``, a pause or stop as state events — journaled and sent like any
other, so they land among the session's parameter changes and status history beside those made
through the API. Mode and direction are part of a planned session and change only between
sessions (they then set what the view shows); reset is not offered by the view (DESIGN.md §2).

In simulation (device driver ``"sim"``) the app also plays the patient's part: it puts the
pedal on the default circle at start, has the virtual patient pedal while a session runs and
rest while it is paused or over, and applies the view's patient strength and manual force.

On start the journal is recovered: a session an earlier run left without a summary (the
process died) is closed as interrupted (``Journal.close_interrupted``) and everything not
acknowledged is sent after the first ``hello``. On SIGINT/SIGTERM a running session is stopped
under control and given a few seconds to reach the backend before the process exits.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from controller import core, defaults
from controller.calibration import load_for_controller
from controller.clock import DEFAULT_SPIN_S, RealClock
from controller.device import DeviceConfig, load_device
from controller.fpvc import DEFAULT_PARAMS, Direction
from controller.kinematics import KinematicsError, Vec3, inverse
from controller.link.client import Backoff, LinkClient, link_url
from controller.link.journal import Journal
from controller.loop import ControlLoop, LoopEvent, PhaseChanged, SessionSummary, StateChanged
from controller.realtime import TickGc, prepare_realtime
from controller.robot.base import RobotError
from controller.robot.calibrated import CalibratedRobot
from controller.robot.factory import make_robot
from controller.robot.fault_socket import FaultSocket
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.safety import Kind
from controller.session import DEFAULT_SAFETY, Mode, SafetyConfig, SessionSpec
from controller.states import Phase, State
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Circle, Line
from controller.view.process import DEFAULT_RATE_HZ, ViewProcess
from controller.view.snapshot import (
    EStop,
    Pause,
    Resume,
    SetDirection,
    SetMode,
    SetParams,
    SimManualForce,
    SimPatientStrength,
    Stop,
    ViewRequest,
    ViewSetup,
    ViewSnapshot,
)

__all__ = ["ControllerApp", "ControllerOptions"]

logger = logging.getLogger(__name__)

SOFTWARE_VERSION: Final = "0.1.0"
SHUTDOWN_SETTLE_S: Final = 5.0
"""How long a stopped session is given at exit to be journaled and reach the backend, s."""
SWITCH_INTERVAL_S: Final = 0.001
"""The GIL hand-over interval: the journal's writer thread can hold the loop's thread back by
at most this much (Python's default, 5 ms, is over two periods at 500 Hz)."""


@dataclass(frozen=True, slots=True)
class ControllerOptions:
    """How ``helrr controller`` was asked to run.

    ``view_port`` None runs no view; 0 lets viser pick a free port. ``period_s`` is the control
    period until a session asks for its own; ``watchdog_s`` the loop watchdog's timeout;
    ``link_hold_s`` how long a session is held without the backend before it is stopped;
    ``idle_safety`` the supervisor's thresholds between sessions; ``realtime`` asks for
    SCHED_FIFO for the loop's thread once the view process and the journal's writer run (they
    keep normal priority; ``helrr controller`` asks unless ``--no-realtime``), and with it
    ``mlockall`` and the garbage collector frozen after start-up and run between ticks only
    (``controller.realtime``); ``spin_s`` is the clock's spin window before each deadline;
    ``cpu`` pins the loop's thread to one CPU (None: any).
    """

    device_path: Path
    backend_url: str
    token: str
    data_dir: Path
    view_port: int | None = defaults.VIEW_PORT
    period_s: float = defaults.PERIOD_S
    seed: int = 0
    watchdog_s: float = defaults.WATCHDOG_S
    link_hold_s: float | None = defaults.LINK_HOLD_S
    status_hz: float = 5.0
    realtime: bool = False
    spin_s: float = DEFAULT_SPIN_S
    cpu: int | None = None
    backoff: Backoff = dataclasses.field(default_factory=Backoff)
    idle_safety: SafetyConfig = DEFAULT_SAFETY
    """The supervisor's thresholds outside sessions (each session brings its own)."""
    sim_fault_socket: Path | None = None
    """Debug only, simulator only: the Unix socket of ``controller.robot.fault_socket``."""

    arm_after_ticks: int = defaults.ARM_AFTER_TICKS
    """Consecutive on-time ticks before the robot is armed (``controller.arming``)."""
    journal_reserve_s: float = defaults.JOURNAL_RESERVE_S
    """A session starts only with this many seconds of journal free in the data directory."""
    uncalibrated: bool = False
    """Run a hardware driver without its calibration file (``controller.calibration``)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 0.0 < self.period_s <= 0.1):
            raise ValueError(f"--period must be within (0, 0.1] s, got {self.period_s}")
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s >= 2 * self.period_s):
            raise ValueError(f"--watchdog must be at least two periods, got {self.watchdog_s}")
        if not (math.isfinite(self.spin_s) and 0.0 <= self.spin_s < self.period_s):
            raise ValueError(f"--spin must be within [0, --period) s, got {self.spin_s}")
        if self.cpu is not None and self.cpu not in os.sched_getaffinity(0):
            allowed = sorted(os.sched_getaffinity(0))
            raise ValueError(f"--cpu must be one of this machine's CPUs {allowed}, got {self.cpu}")

        if self.arm_after_ticks < 1:
            raise ValueError(f"--arm-after-ticks must be ≥ 1, got {self.arm_after_ticks}")
        if not (math.isfinite(self.journal_reserve_s) and self.journal_reserve_s >= 0.0):
            raise ValueError(f"--journal-reserve must be ≥ 0 s, got {self.journal_reserve_s}")
        if self.view_port is not None and not 0 <= self.view_port <= 65535:
            raise ValueError(f"--view-port must be within 0–65535, got {self.view_port}")
        link_url(self.backend_url)  # raises ValueError naming --backend


class ControllerApp:
    """The controller process of one robot (see the module text).

    Raises (from the constructor) ``DeviceError`` for a bad device file and ``ValueError`` for
    bad options; ``run`` raises ``JournalError`` when the data directory is unusable and
    ``ViewProcessError`` when the view cannot start.
    """

    def __init__(self, options: ControllerOptions) -> None:
        self.options = options
        self.device: DeviceConfig = load_device(options.device_path)
        self.tick_gc = TickGc() if options.realtime else None
        self.clock = RealClock(spin_s=options.spin_s, between_ticks=self.tick_gc)
        simulated = self.device.driver == "sim"
        self.patient = VirtualPatient(seed=options.seed) if simulated else None
        self._phase: Phase | None = None
        self.calibration = load_for_controller(self.device, options.device_path,
                                               uncalibrated=options.uncalibrated)  # fmt: skip
        self.robot = make_robot(self.device, self.clock.now, patient=self.patient,
                                seed=options.seed, period_s=options.period_s)  # fmt: skip
        if self.calibration is not None:
            self.robot = CalibratedRobot(self.robot, self.calibration)
        if isinstance(self.robot, SimRobot):
            # The patient needs the pedal on a path; the simulator starts at the circle's centre.
            self.robot.place(DEFAULT_CIRCLE.point_at(0.0))
        self.fault_socket: FaultSocket | None = None
        if options.sim_fault_socket is not None:
            if not isinstance(self.robot, SimRobot):
                raise ValueError(
                    f"--sim-fault-socket is for the simulator only; {options.device_path} "
                    f"drives a real robot ({self.device.driver})"
                )
            self.fault_socket = FaultSocket(self.robot, options.sim_fault_socket)
        self.loop = ControlLoop(self.robot, self.device, self.clock, period_s=options.period_s,
                                safety=options.idle_safety,
                                watchdog_timeout_s=options.watchdog_s,
                                arm_after_ticks=options.arm_after_ticks)  # fmt: skip
        report_to = getattr(self.robot, "report_to", None)
        if report_to is not None:
            # A fieldbus driver's own detections (EMCY, heartbeat loss) become safety events.
            loop = self.loop
            report_to(lambda kind, message, value, threshold: loop.report(
                kind, message, value=value, threshold=threshold))  # fmt: skip
        self.journal = Journal(options.data_dir / "journal")
        self.view: ViewProcess | None = None
        self.client: LinkClient | None = None
        self.view_mode: Mode = "motomed"
        self.view_direction: Direction = "ccw"
        self._view_requests = 0
        self._last_pedal: tuple[float, Vec3] | None = None
        self._stop = asyncio.Event()
        self._stop_reason = "stop requested"

    # --- lifecycle ----------------------------------------------------------------------------

    async def _connect_robot(self) -> None:
        """A fieldbus driver's start-up (CANopen's SDO configuration) before the first tick, so
        that the loop does not take it for a robot that does not answer; a failure is logged and
        left to the loop, whose reads retry it."""
        connect = getattr(self.robot, "connect", None)
        if connect is None:
            return
        try:
            await connect()
        except RobotError as exc:
            logger.error("robot start-up failed (the loop retries): %s", exc)

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask ``run`` to shut down (safe from a signal handler on the event loop)."""
        self._stop_reason = reason
        self._stop.set()

    async def run(self) -> int:
        """Run until ``request_stop`` (or SIGINT/SIGTERM); returns the exit status."""
        options = self.options
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._install_signals()
        recovered = self.journal.recover()
        self.journal.start()
        for session_id in recovered:
            if not self.journal.sessions[session_id].has_summary:
                self.journal.close_interrupted(
                    session_id,
                    "the controller process ended during the session and was restarted; the "
                    "robot stopped with it",
                )
        view_port = None
        if options.view_port is not None:
            self.view = self._make_view(options.view_port)
            view_port = self.view.start()
        # Only now: the view process and the journal's writer thread were started at normal
        # priority on any CPU and keep it (a SCHED_FIFO policy and an affinity are inherited by
        # threads and processes started after it; a view or writer at the loop's priority could
        # starve it).
        prepare_realtime(fifo=options.realtime, lock=options.realtime, cpu=options.cpu,
                         tick_gc=self.tick_gc)  # fmt: skip
        self.client = LinkClient(
            self.loop, self.journal, self.device, url=link_url(options.backend_url),
            token=options.token, software_version=SOFTWARE_VERSION, view_port=view_port,
            status_hz=options.status_hz, backoff=options.backoff,
            link_hold_s=options.link_hold_s, seed=options.seed,
            journal_reserve_s=options.journal_reserve_s,
        )  # fmt: skip
        refusal = self.client.storage_refusal(options.period_s)
        if refusal is not None:
            logger.error("sessions will be refused until this is fixed: %s", refusal)
        self.client.observers.append(self._observe)
        logger.info("controller for %r (%s driver) at %.0f Hz, backend %s, view %s",
                    self.device.name, self.device.driver, 1.0 / options.period_s,
                    self.client.url, f"port {view_port}" if view_port else "off")  # fmt: skip
        logger.info("per-tick pure core: %s", core.describe())

        if self.fault_socket is not None:
            await self.fault_socket.start()
        await self._connect_robot()
        tasks = [
            asyncio.create_task(self.loop.run(), name="helrr-control-loop"),
            asyncio.create_task(self.client.run(), name="helrr-link"),
        ]
        if self.view is not None:
            tasks.append(asyncio.create_task(self._view_loop(self.view), name="helrr-view"))
        stop = asyncio.create_task(self._stop.wait())
        status = 0
        try:
            done, _ = await asyncio.wait([*tasks, stop], return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task is not stop and task.exception() is not None:
                    logger.error("%s failed", task.get_name(), exc_info=task.exception())
                    status = 1
            await self._shutdown(tasks)
        finally:
            stop.cancel()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, stop, return_exceptions=True)
            await self.journal.close()
            if self.fault_socket is not None:
                await self.fault_socket.close()
            if self.view is not None:
                self.view.stop()
            close = getattr(self.robot, "close", None)
            if close is not None:
                with contextlib.suppress(Exception):
                    await close()
            self.clock.close()
            if self.tick_gc is not None:
                self.tick_gc.stop()
        return status

    async def _shutdown(self, tasks: list[asyncio.Task[None]]) -> None:
        loop_task = tasks[0]
        if loop_task.done():
            return
        if self.loop.session_id is not None:
            # Recorded as what it is: a shutdown (a safety event, a safe stop, the summary's
            # reason "safe stop: shutdown"), never as a therapist's "stopped by request".
            self.loop.report(Kind.SHUTDOWN, f"the controller process was asked to exit "
                             f"({self._stop_reason}) during the session")  # fmt: skip
            logger.info("stopping session %s before exit", self.loop.session_id)
            if self.client is not None and not await self.client.settle(SHUTDOWN_SETTLE_S):
                logger.warning("the session's last items did not all reach the backend; the "
                               "journal keeps them for the next start")  # fmt: skip
        self.loop.request_exit()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait_for(loop_task, 2.0)
        if self.client is not None:
            self.client.pump_once()

    def _install_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(signum, self.request_stop, signal.Signals(signum).name)

    # --- simulation ---------------------------------------------------------------------------

    def _observe(self, event: LoopEvent) -> None:
        """Loop events (from the link's pump, off the tick): the virtual patient's task.

        The patient pedals while the session runs and rests while it is paused: the virtual
        patient keeps trying to hold its cadence, and against a held pedal its effort would
        wind up to its full strength, far above the spasm threshold a resume must be under.
        """
        if isinstance(event, StateChanged) and event.to_state is State.RUNNING:
            spec = None if self.client is None else self.client.specs.get(event.session_id or "")
            if spec is not None:
                # Between sessions the view names the last session's mode, not a default the
                # therapist never chose (until the view's own Mode control changes it).
                self.view_mode, self.view_direction = spec.mode, spec.direction
        patient = self.patient
        if patient is None or self.client is None:
            return
        if isinstance(event, PhaseChanged):
            # The patient rests while the robot brings the pedal to the path's start (a person
            # is asked to relax then) and starts pedalling when the program begins.
            self._phase = event.phase
            if event.phase is Phase.APPROACH:
                if patient.in_task:
                    patient.end_task()
            elif not patient.in_task and self.loop.state is State.RUNNING:
                self._start_task(patient, event.session_id)
        elif isinstance(event, StateChanged):
            if event.to_state is State.RUNNING:
                if event.from_state is State.PAUSED and self._phase is not Phase.APPROACH:
                    self._start_task(patient, event.session_id)
            elif patient.in_task:
                patient.end_task()
        elif isinstance(event, SessionSummary) and patient.in_task:
            patient.end_task()

    def _start_task(self, patient: VirtualPatient, session_id: str | None) -> None:
        assert self.client is not None
        spec = self.client.specs.get(session_id or "")
        if spec is not None:
            patient.start_task(spec.trajectory.build(), spec.mode, spec.direction)

    # --- the view -----------------------------------------------------------------------------

    def _make_view(self, port: int) -> ViewProcess:
        patient = self.patient
        setup = ViewSetup.from_device(
            self.device,
            hip_mm=None if patient is None else patient.profile.hip_mm,
            patient_strength_n=None if patient is None else patient.profile.strength_n,
        )
        return ViewProcess(setup, port=port)

    async def _view_loop(self, view: ViewProcess) -> None:
        period_s = 1.0 / DEFAULT_RATE_HZ
        while True:
            for request in view.poll_requests():
                self.apply_view_request(request)
            if view.due():
                snapshot = self.snapshot()
                if snapshot is not None:
                    view.publish(snapshot)
            await asyncio.sleep(period_s)

    def _session_spec(self) -> SessionSpec | None:
        session_id = self.loop.session_id
        if session_id is None or self.client is None:
            return None
        return self.client.specs.get(session_id)

    def snapshot(self) -> ViewSnapshot | None:
        """The loop's state for the view (None before the first reading)."""
        status = self.loop.status()
        pedal = status.pedal_mm
        spec = self._session_spec()
        sample = self.loop.telemetry.last_sample() if status.session_id is not None else None
        if sample is not None:
            lengths: Vec3 = (float(sample["len1_mm"]), float(sample["len2_mm"]),
                             float(sample["len3_mm"]))  # fmt: skip
        else:
            try:
                lengths = inverse(pedal, self.device.geometry)
            except KinematicsError:
                return None  # no reading yet (the pedal is still at the origin)
        now = time.monotonic()
        speed = 0.0
        if self._last_pedal is not None and now > self._last_pedal[0]:
            before = self._last_pedal[1]
            speed = math.dist(pedal, before) / (now - self._last_pedal[0])
        self._last_pedal = (now, pedal)
        mode: Mode = self.view_mode if spec is None else spec.mode
        trajectory: Circle | Line
        if spec is not None:
            built = spec.trajectory.build()
            assert isinstance(built, Circle | Line)
            trajectory = built
        else:
            trajectory = DEFAULT_CIRCLE if mode == "motomed" else DEFAULT_LINE
        return ViewSnapshot(
            tick=status.tick,
            t_s=status.time_s,
            state=status.state.value,
            phase="" if status.phase is None else status.phase.name.lower(),
            mode=mode,
            direction=self.view_direction if spec is None else spec.direction,
            lengths_mm=lengths,
            pedal_mm=pedal,
            mcf_raw_n=status.mcf_n,
            mcf_filtered_n=status.mcf_filtered_n,
            error_mm=status.error_mm,
            speed_mm_s=speed,
            v_t_mm_s=0.0 if sample is None else float(sample["v_t_mm_s"]),
            path_phase=0.0 if sample is None else float(sample["path_phase"]),
            cycles=status.cycles,
            flags=0 if sample is None else int(sample["flags"]),
            trajectory=trajectory,
            params=DEFAULT_PARAMS if status.params is None else status.params,
        )

    def apply_view_request(self, request: ViewRequest) -> None:
        """Carry out a GUI request through the loop's own command methods (see the module
        text); a refusal is logged, never raised."""
        loop = self.loop
        self._view_requests += 1
        request_id = f"viser-{self._view_requests}"
        who = request.by or "anonymous (not through the backend's proxy)"
        try:
            if isinstance(request, SetParams):
                # ``by`` reaches the record: the backend stores the change as made by that user.
                loop.set_params(request.params, source="viser", by=request.by,
                                request_id=request_id)  # fmt: skip
            elif isinstance(request, Pause):
                loop.pause(request_id=request_id, by=request.by)
            elif isinstance(request, Resume):
                loop.resume(request_id=request_id, by=request.by)
            elif isinstance(request, Stop):
                loop.stop(request_id=request_id, by=request.by)
            elif isinstance(request, EStop):
                loop.estop(request_id=request_id, by=request.by)
            elif isinstance(request, SetMode | SetDirection):
                if loop.session_id is not None:
                    raise ValueError("mode and direction belong to the planned session; they "
                                     "change between sessions")  # fmt: skip
                if isinstance(request, SetMode):
                    self.view_mode = request.mode
                else:
                    self.view_direction = request.direction
            elif isinstance(request, SimPatientStrength):
                if self.patient is None:
                    raise ValueError("no virtual patient: this robot is not simulated")
                self.patient.profile = dataclasses.replace(
                    self.patient.profile, strength_n=request.strength_n
                )
            elif isinstance(request, SimManualForce):
                if not isinstance(self.robot, SimRobot):
                    raise ValueError("a manual force needs the simulated robot")
                self.robot.external_force_n = request.force_n
        except ValueError as exc:
            logger.warning("view request %s by %s refused: %s", request.kind, who, exc)
        else:
            logger.info("view request %s by %s applied (%s)", request.kind, who, request_id)
