"""How many simulated robots, each streaming telemetry at the default 500 Hz over the robot link,
one backend ingests with zero loss on this machine.

The backend runs as ``helrr serve`` in a process of its own (SQLite in a temporary directory by
default, or ``--database URL``) with ``--link-workers`` link worker processes (default 1; 0 puts
the link in the API process, as before). Each simulated robot is a lightweight sender in this
process: it dials the link port's ``/api/v1/robot/link`` with its own robot token, says hello,
then sends one real 50-sample ``telemetry`` chunk every 100 ms (deadline-scheduled: 500
samples/s) and a ``status`` at 2 Hz, and reads the backend's cumulative acks. For each robot
count the run reports chunks sent, acknowledged and stored, lost (acknowledged but not stored:
must be 0), ack latency (send → ack) p50/p99/max, the CPU time per chunk of the link workers,
of the API process and of the senders themselves, the load average, and the verdict: zero loss
means every chunk sent was acknowledged and is stored, and the backend kept up (p99 ack latency
under ``--max-p99-s``, no backlog growing at the end).

    .venv/bin/python bench/bench_ingest_robots.py                      # 1, 5, 10, 20, 40, 60, 80
    .venv/bin/python bench/bench_ingest_robots.py --robots 10 30 --duration 20
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sqlalchemy as sa
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from backend.api.routes.robots import register_robot
from backend.db import make_engine, make_session_factory, upgrade_database
from backend.models import Subject, TelemetryChunk, TrainingSession, User
from controller.device import load_default_device
from controller.link.messages import PROTOCOL_VERSION
from controller.telemetry import TELEMETRY_COLUMNS

CHUNK_SAMPLES = 50
CHUNK_PERIOD_S = 0.1
STATUS_PERIOD_S = 0.5


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
    return port


def prepare(url: str, n_robots: int) -> list[tuple[str, int]]:
    """Register ``n_robots`` robots, each with a running session; returns (token, session id)."""
    upgrade_database(url)
    engine = make_engine(url)
    pairs: list[tuple[str, int]] = []
    try:
        with make_session_factory(engine)() as db:
            stamp = time.monotonic_ns()
            therapist = User(username=f"bench{stamp}", password_hash="!", role="therapist")
            subject = Subject(code=f"BENCH-{stamp}")
            db.add_all([therapist, subject])
            db.flush()
            for index in range(n_robots):
                robot, token = register_robot(db=db, name=f"bench-{stamp}-{index}")
                session = TrainingSession(
                    subject_id=subject.id, robot_id=robot.id, therapist_id=therapist.id,
                    mode="motomed", trajectory={"kind": "circle"}, direction="ccw",
                    program={"period_s": 0.002}, params_at_start={}, params_current={},
                    duration_target_s=600.0, status="running", synthetic=True,
                )  # fmt: skip
                db.add(session)
                db.flush()
                pairs.append((token, session.id))
            db.commit()
    finally:
        engine.dispose()
    return pairs


def stored_chunks(url: str, session_ids: list[int]) -> int:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            count = connection.scalar(
                sa.select(sa.func.count())
                .select_from(TelemetryChunk)
                .where(TelemetryChunk.session_id.in_(session_ids))
            )
    finally:
        engine.dispose()
    return int(count or 0)


def hello_frame() -> str:
    device = load_default_device().to_dict()
    return json.dumps(
        {
            "type": "hello", "protocol_version": PROTOCOL_VERSION,
            "software_version": "bench", "state": "running",
            "device": {"name": device["name"], "version": device["version"], "driver": "sim",
                       "geometry": device["geometry"], "limits": device["limits"]},
        }
    )  # fmt: skip


class FrameMaker:
    """A simulated robot's telemetry frames, cheap to make so that 50 senders in one process do
    not become the bottleneck: the random sample columns are drawn once (a few sets, rotated)
    and kept as JSON text; only ``tick`` and ``t_s`` are computed per chunk."""

    SETS = 4

    def __init__(self, session_id: int, rng: np.random.Generator) -> None:
        self.head = f'{{"type":"telemetry","session_id":"{session_id}","seq":'
        self.fixed: list[str] = []
        for _ in range(self.SETS):
            parts = []
            for column in TELEMETRY_COLUMNS:
                if column.name in ("tick", "t_s"):
                    continue
                if column.dtype == "<f8":
                    values = rng.normal(0.0, 50.0, CHUNK_SAMPLES).astype("<f8")
                else:
                    values = np.zeros(CHUNK_SAMPLES, dtype=column.dtype)
                parts.append(f'"{column.name}":"{base64.b64encode(values.tobytes()).decode()}"')
            self.fixed.append(",".join(parts))

    def frame(self, seq: int) -> str:
        first_tick = seq * CHUNK_SAMPLES
        ticks = np.arange(first_tick, first_tick + CHUNK_SAMPLES, dtype="<i8")
        tick_text = base64.b64encode(ticks.tobytes()).decode()
        t_text = base64.b64encode((ticks * 0.002).astype("<f8").tobytes()).decode()
        return (
            f'{self.head}{seq},"first_tick":{first_tick},"n_samples":{CHUNK_SAMPLES},'
            f'"columns":{{"tick":"{tick_text}","t_s":"{t_text}",{self.fixed[seq % self.SETS]}}}}}'
        )


def status_frame(session_id: int, tick: int) -> str:
    return json.dumps(
        {"type": "status", "state": "running", "phase": "active", "session_id": str(session_id),
         "tick": tick, "time_s": tick * 0.002, "pedal_mm": [0.0, -670.0, 570.0], "error_mm": 0.4,
         "speed_mm_s": 80.0, "mcf_n": 15.0, "cycles": 0, "overruns": 0, "dropped_samples": 0}
    )  # fmt: skip


@dataclass
class RobotRun:
    session_id: int
    sent_at: dict[int, float] = field(default_factory=dict)
    acked: int = -1
    sent: int = 0
    latencies_s: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def on_ack(self, seq: int, now: float) -> None:
        for acked in range(self.acked + 1, seq + 1):
            sent = self.sent_at.pop(acked, None)
            if sent is not None:
                self.latencies_s.append(now - sent)
        self.acked = max(self.acked, seq)


async def reader(websocket: ClientConnection, run: RobotRun) -> None:
    with contextlib.suppress(ConnectionClosed):
        await _read(websocket, run)


async def _read(websocket: ClientConnection, run: RobotRun) -> None:
    async for frame in websocket:
        message = json.loads(frame)
        if message["type"] == "ack" and message["stream"] == "telemetry":
            run.on_ack(int(message["seq"]), time.perf_counter())
        elif message["type"] == "error":
            run.errors.append(message["reason"])


async def robot(url: str, token: str, run: RobotRun, duration_s: float, drain_s: float) -> int:
    """One simulated controller; returns the number of chunks it sent."""
    rng = np.random.default_rng(run.session_id)
    try:
        await _stream(url, token, run, duration_s=duration_s, drain_s=drain_s, rng=rng)
    except ConnectionClosed as exc:
        run.errors.append(f"link closed: {exc}")
    return run.sent


async def _stream(
    url: str,
    token: str,
    run: RobotRun,
    *,
    duration_s: float,
    drain_s: float,
    rng: np.random.Generator,
) -> None:
    async with connect(
        url,
        additional_headers={"Authorization": f"Bearer {token}"},
        max_size=2**22,
        compression=None,  # as the controller's link client: no deflate per frame
    ) as websocket:
        await websocket.send(hello_frame())
        listening = asyncio.create_task(reader(websocket, run))
        maker = FrameMaker(run.session_id, rng)
        start = time.perf_counter()
        seq = 0
        next_status = start
        while time.perf_counter() - start < duration_s:
            deadline = start + seq * CHUNK_PERIOD_S
            delay = deadline - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            frame = maker.frame(seq)
            run.sent_at[seq] = time.perf_counter()
            await websocket.send(frame)
            run.sent += 1
            seq += 1
            if time.perf_counter() >= next_status:
                await websocket.send(status_frame(run.session_id, seq * CHUNK_SAMPLES))
                next_status += STATUS_PERIOD_S
        drain_end = time.perf_counter() + drain_s
        while run.acked < seq - 1 and time.perf_counter() < drain_end:
            await asyncio.sleep(0.05)
        listening.cancel()


@dataclass(frozen=True)
class Result:
    robots: int
    sent: int
    acked: int
    stored: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    errors: int
    zero_loss: bool


async def measure(
    base_url: str, db_url: str, n_robots: int, duration_s: float, max_p99_s: float
) -> Result:
    pairs = prepare(db_url, n_robots)
    runs = [RobotRun(session_id) for _token, session_id in pairs]
    link = base_url.replace("http://", "ws://") + "/api/v1/robot/link"
    sent = await asyncio.gather(
        *(robot(link, token, run, duration_s, drain_s=10.0)
          for (token, _sid), run in zip(pairs, runs, strict=True))
    )  # fmt: skip
    latencies = sorted(value for run in runs for value in run.latencies_s)
    acked = sum(run.acked + 1 for run in runs)
    stored = stored_chunks(db_url, [session_id for _token, session_id in pairs])
    p99 = latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))] if latencies else 0.0
    errors = sum(len(run.errors) for run in runs)
    total = sum(sent)
    return Result(
        robots=n_robots, sent=total, acked=acked, stored=stored,
        p50_ms=1000 * (statistics.median(latencies) if latencies else 0.0), p99_ms=1000 * p99,
        max_ms=1000 * (latencies[-1] if latencies else 0.0), errors=errors,
        zero_loss=acked == total == stored and errors == 0 and p99 <= max_p99_s,
    )  # fmt: skip


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _worker_pids(base: str) -> list[int]:
    import urllib.request  # noqa: PLC0415

    with urllib.request.urlopen(f"{base}/api/v1/health", timeout=10) as response:
        workers = json.loads(response.read()).get("link_workers") or []
    return [int(worker["pid"]) for worker in workers if worker.get("pid")]


def wait_for_health(url: str, process: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    import urllib.request  # noqa: PLC0415

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"helrr serve exited with {process.returncode}")
        try:
            with urllib.request.urlopen(f"{url}/api/v1/health", timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
    raise SystemExit("helrr serve did not come up")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 5, 10, 20, 40, 60, 80])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per robot count")
    parser.add_argument("--max-p99-s", type=float, default=1.0, help="ack p99 that still keeps up")
    parser.add_argument("--database", default=None, help="SQLAlchemy URL (default: temp SQLite)")
    parser.add_argument("--keep-going", action="store_true", help="continue past the first loss")
    parser.add_argument(
        "--link-workers", type=int, default=1, help="link worker processes (0: the link in the API)"
    )
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as data_dir:
        db_url = args.database or f"sqlite:///{Path(data_dir) / 'helrr.db'}"
        upgrade_database(db_url)
        port, link_port = free_port(), free_port()
        env = {**os.environ, "HELRR_DATA_DIR": data_dir, "DATABASE_URL": db_url}
        env.pop("REDIS_URL", None)
        log_path = Path(data_dir) / "server.log"
        log = log_path.open("wb")
        server = subprocess.Popen(
            [sys.executable, "-m", "helrr", "serve", "--port", str(port), "--link-port",
             str(link_port), "--link-workers", str(args.link_workers)],
            env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        base = f"http://127.0.0.1:{port}"
        link_base = f"http://127.0.0.1:{link_port}" if args.link_workers else base
        try:
            wait_for_health(base, server)
            wait_for_health(link_base, server)
            worker_pids = _worker_pids(base) if args.link_workers else [server.pid]
            print(f"backend: helrr serve, {args.link_workers} link worker(s), "
                  f"{db_url.split(':')[0]}; "
                  f"{os.cpu_count()} CPUs shared with the senders, load average "
                  f"{os.getloadavg()[0]:.1f}")  # fmt: skip
            print(
                f"each robot: {CHUNK_SAMPLES}-sample chunk every {CHUNK_PERIOD_S * 1000:.0f} ms "
                f"(500 Hz), status at {1 / STATUS_PERIOD_S:g} Hz, {args.duration:g} s per step"
            )
            print(
                f"{'robots':>6} {'chunks/s':>8} {'sent':>6} {'acked':>6} {'stored':>6} "
                f"{'lost':>4} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'link cpu':>8} "
                f"{'api cpu':>7} {'sender':>6} {'errors':>6} {'load':>5}  zero loss"
            )
            print(f"{'':>57}{'(ms of CPU per chunk sent)':>32}")  # fmt: skip
            best = 0
            for count in args.robots:
                sender_before = time.process_time()
                api_before = cpu_seconds(server.pid)
                link_before = sum(cpu_seconds(pid) for pid in worker_pids)
                result = asyncio.run(
                    measure(link_base, db_url, count, args.duration, args.max_p99_s)
                )
                sent = max(1, result.sent)
                link_ms = 1000 * (sum(cpu_seconds(pid) for pid in worker_pids) - link_before) / sent
                api_ms = 1000 * (cpu_seconds(server.pid) - api_before) / sent
                sender_ms = 1000 * (time.process_time() - sender_before) / sent
                # Acks are cumulative and follow the commit: an acked chunk not stored is lost.
                lost = max(0, result.acked - result.stored)
                print(f"{result.robots:>6} {result.sent / args.duration:>8.0f} {result.sent:>6} "
                      f"{result.acked:>6} {result.stored:>6} {lost:>4} {result.p50_ms:>7.1f} "
                      f"{result.p99_ms:>7.1f} {result.max_ms:>7.1f} {link_ms:>8.2f} "
                      f"{api_ms:>7.2f} {sender_ms:>6.2f} {result.errors:>6} "
                      f"{os.getloadavg()[0]:>5.1f}  "
                      f"{'yes' if result.zero_loss else 'NO'}", flush=True)  # fmt: skip
                if result.zero_loss:
                    best = max(best, count)
                else:
                    problems = [
                        line for line in log_path.read_text(errors="replace").splitlines()
                        if " ERROR " in line or "Error" in line
                    ]  # fmt: skip
                    for line in problems[-5:]:
                        print(f"  backend: {line[:160]}")
                    if not args.keep_going:
                        break
            print(f"most robots ingested with zero loss: {best} (load average now "
                  f"{os.getloadavg()[0]:.1f})")  # fmt: skip
        finally:
            server.terminate()
            server.wait(timeout=20)
            log.close()


if __name__ == "__main__":
    main()
