"""Robots streaming at 500 Hz through the robot link while clients hammer the API: does reading
data hold up therapy?

``helrr serve`` runs in a process of its own (``--link-workers`` link worker processes beside
the API; ``--link-workers 0`` is the layout before them: the link in the API process). For each
robot count, that many simulated controllers (this process, one asyncio loop) each send a real
50-sample ``telemetry`` chunk every 100 ms and a ``status`` at 2 Hz, with the controller's own
WebSocket keepalive (ping every 5 s, link lost when no pong within 5 s). Meanwhile ``--clients``
API clients (a separate process, so their parsing does not slow the robots) loop for
``--duration`` seconds over: list sessions, download a session's CSV, its JSON, and its
subject's zip (a completed session of ``--export-samples`` samples).

Printed per robot count: ingest lag (chunk sent → its ack, which the backend sends only after
the commit) p50/p99/max; chunks sent/acked/stored; link losses (a closed link, as the
controller's ping timeout would make) and the longest gap between acks (a gap above 5 s would
have paused the session); API latency p50/p99 per route; export throughput.

    .venv/bin/python bench/bench_api_under_load.py                     # 1 and 5 robots, 60 s
    .venv/bin/python bench/bench_api_under_load.py --duration 15 --clients 20 --robots 1
    .venv/bin/python bench/bench_api_under_load.py --link-workers 0    # the old layout
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from bench_export import _fill
from bench_ingest_robots import (
    CHUNK_PERIOD_S,
    CHUNK_SAMPLES,
    STATUS_PERIOD_S,
    free_port,
    hello_frame,
    prepare,
    status_frame,
    stored_chunks,
    telemetry_frame,
    wait_for_health,
)
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from backend.db import make_engine, make_session_factory, upgrade_database

PING_S = 5.0
"""The controller's keepalive (controller.link.client: ping_interval = ping_timeout = 5 s)."""
PAUSE_GAP_S = 5.0


def _quantile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


# --- robots -------------------------------------------------------------------------------------


@dataclass
class Robot:
    session_id: int
    sent_at: dict[int, float] = field(default_factory=dict)
    sent: int = 0
    acked: int = -1
    lags_s: list[float] = field(default_factory=list)
    ack_times: list[float] = field(default_factory=list)
    losses: list[str] = field(default_factory=list)


async def _read(websocket: Any, robot: Robot) -> None:
    async for frame in websocket:
        message = json.loads(frame)
        if message.get("type") == "ack" and message.get("stream") == "telemetry":
            now = time.perf_counter()
            seq = int(message["seq"])
            for acked in range(robot.acked + 1, seq + 1):
                sent = robot.sent_at.pop(acked, None)
                if sent is not None:
                    robot.lags_s.append(now - sent)
            robot.acked = max(robot.acked, seq)
            robot.ack_times.append(now)


async def stream(url: str, token: str, robot: Robot, duration_s: float, drain_s: float) -> None:
    rng = np.random.default_rng(robot.session_id)
    try:
        async with connect(
            url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=2**22,
            ping_interval=PING_S, ping_timeout=PING_S,
        ) as websocket:  # fmt: skip
            await websocket.send(hello_frame())
            reader = asyncio.create_task(_read(websocket, robot))
            start = time.perf_counter()
            next_status = start
            while time.perf_counter() - start < duration_s:
                delay = start + robot.sent * CHUNK_PERIOD_S - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                robot.sent_at[robot.sent] = time.perf_counter()
                await websocket.send(telemetry_frame(robot.session_id, robot.sent, rng))
                robot.sent += 1
                if time.perf_counter() >= next_status:
                    await websocket.send(status_frame(robot.session_id, robot.sent * 50))
                    next_status += STATUS_PERIOD_S
                if reader.done():
                    break
            end = time.perf_counter() + drain_s
            while robot.acked < robot.sent - 1 and time.perf_counter() < end and not reader.done():
                await asyncio.sleep(0.05)
            if reader.done() and reader.exception() is not None:
                raise reader.exception()  # type: ignore[misc]
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                await reader
    except (ConnectionClosed, OSError, TimeoutError) as exc:
        robot.losses.append(f"{type(exc).__name__}: {exc}")


def max_gap_s(robot: Robot, started: float) -> float:
    times = [started, *robot.ack_times]
    return max((b - a for a, b in itertools.pairwise(times)), default=float("inf"))


# --- API clients (a process of their own) -------------------------------------------------------

ROUTES = ("list sessions", "export.csv", "export.json", "export.zip")


async def _client(
    base: str, token: str, paths: dict[str, str], *, index: int, end: float, out: dict[str, Any]
) -> None:
    async with httpx.AsyncClient(
        base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=120.0
    ) as client:
        turn = index
        while time.perf_counter() < end:
            route = ROUTES[turn % len(ROUTES)]
            turn += 1
            start = time.perf_counter()
            size = 0
            try:
                async with client.stream("GET", paths[route]) as response:
                    async for piece in response.aiter_bytes():
                        size += len(piece)
                    status = response.status_code
            except httpx.HTTPError as exc:
                out["errors"].append(f"{route}: {type(exc).__name__}")
                continue
            elapsed = time.perf_counter() - start
            if status != 200:
                out["errors"].append(f"{route}: HTTP {status}")
                continue
            out["latency"][route].append(elapsed)
            out["bytes"][route] += size


def run_clients(
    base: str, token: str, paths: dict[str, str], n: int, rest: tuple[float, Any]
) -> None:
    duration_s, queue = rest
    out: dict[str, Any] = {
        "latency": {route: [] for route in ROUTES},
        "bytes": dict.fromkeys(ROUTES, 0),
        "errors": [],
    }

    async def main() -> None:
        end = time.perf_counter() + duration_s
        await asyncio.gather(
            *(_client(base, token, paths, index=i, end=end, out=out) for i in range(n))
        )

    asyncio.run(main())
    queue.put(out)


# --- one run ------------------------------------------------------------------------------------


def link_worker_pids(base: str) -> list[int]:
    workers = httpx.get(f"{base}/api/v1/health", timeout=10).json().get("link_workers") or []
    return [int(w["pid"]) for w in workers if w.get("pid")]


def cpu_seconds(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        with contextlib.suppress(OSError):
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def measure(args: argparse.Namespace, urls: tuple[str, str, str], paths: dict[str, str],
            token: str, n_robots: int) -> None:  # fmt: skip
    base, link_url, db_url = urls
    pairs = prepare(db_url, n_robots)
    robots = [Robot(session_id) for _token, session_id in pairs]
    queue: Any = multiprocessing.get_context("spawn").Queue()
    clients = multiprocessing.get_context("spawn").Process(
        target=run_clients, args=(base, token, paths, args.clients, (args.duration, queue))
    )
    clients.start()
    started = time.perf_counter()

    async def all_robots() -> None:
        await asyncio.gather(
            *(stream(link_url, robot_token, robot, args.duration, drain_s=args.drain)
              for (robot_token, _sid), robot in zip(pairs, robots, strict=True))
        )  # fmt: skip

    asyncio.run(all_robots())
    api = queue.get(timeout=args.duration + 600)
    clients.join(30)
    lags = [lag for robot in robots for lag in robot.lags_s]
    sent = sum(robot.sent for robot in robots)
    acked = sum(robot.acked + 1 for robot in robots)
    stored = stored_chunks(db_url, [robot.session_id for robot in robots])
    losses = [loss for robot in robots for loss in robot.losses]
    gap = max(max_gap_s(robot, started) for robot in robots)
    pauses = sum(1 for robot in robots if robot.losses or max_gap_s(robot, started) > PAUSE_GAP_S)
    print(f"\n{n_robots} robot(s) at 500 Hz + {args.clients} API clients, {args.duration:g} s "
          f"(load average {os.getloadavg()[0]:.1f})")  # fmt: skip
    print(f"  ingest lag (sent → acked): p50 {1000 * _quantile(lags, 0.5):.0f} ms, "
          f"p99 {1000 * _quantile(lags, 0.99):.0f} ms, max {1000 * max(lags, default=0):.0f} ms; "
          f"behind at the end: {(sent - acked) * CHUNK_SAMPLES} samples")  # fmt: skip
    print(f"  chunks sent {sent}, acked {acked}, stored {stored}; link losses {len(losses)}; "
          f"longest ack gap {gap:.2f} s; sessions that would pause: {pauses}")  # fmt: skip
    for loss in losses[:3]:
        print(f"    lost: {loss[:140]}")
    for route in ROUTES:
        values = api["latency"][route]
        mib = api["bytes"][route] / 2**20
        print(f"  {route:14s} {len(values):5d} done  p50 {_quantile(values, 0.5):6.2f} s  "
              f"p99 {_quantile(values, 0.99):6.2f} s  "
              f"{mib / args.duration:7.1f} MiB/s")  # fmt: skip
    csv = api["latency"]["export.csv"]
    if csv:
        rows_s = args.export_samples * len(csv) / args.duration
        print(
            f"  CSV export throughput: {rows_s:,.0f} rows/s over all clients; one "
            f"{args.export_samples}-row CSV at the median: {statistics.median(csv):.2f} s"
        )
    if api["errors"]:
        print(f"  API errors: {len(api['errors'])} (first: {api['errors'][0]})")
    verdict = pauses == 0 and not losses and acked == sent == stored
    verdict = verdict and _quantile(lags, 0.99) < 1.0
    print(
        f"  target (zero pauses, zero loss, ingest lag p99 < 1 s): {'met' if verdict else 'MISSED'}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per robot count")
    parser.add_argument("--drain", type=float, default=30.0, help="wait for the last acks (s)")
    parser.add_argument("--export-samples", type=int, default=10_000)
    parser.add_argument("--link-workers", type=int, default=1, help="0: the link in the API")
    parser.add_argument("--database", default=None, help="SQLAlchemy URL (default temp SQLite)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as data_dir:
        db_url = args.database or f"sqlite:///{Path(data_dir) / 'helrr.db'}"
        upgrade_database(db_url)
        factory = make_session_factory(make_engine(db_url))
        session_id, subject_id, token = _fill(factory, args.export_samples)
        factory.kw["bind"].dispose()
        paths = {
            "list sessions": "/api/v1/sessions",
            "export.csv": f"/api/v1/sessions/{session_id}/export.csv",
            "export.json": f"/api/v1/sessions/{session_id}/export.json",
            "export.zip": f"/api/v1/subjects/{subject_id}/export.zip",
        }
        port, link_port = free_port(), free_port()
        env = {**os.environ, "HELRR_DATA_DIR": data_dir, "DATABASE_URL": db_url,
               "HELRR_LINK_GRACE_S": "3600"}  # fmt: skip
        env.pop("REDIS_URL", None)
        log_path = Path(data_dir) / "server.log"
        with log_path.open("wb") as log:
            server = subprocess.Popen(
                [sys.executable, "-m", "helrr", "serve", "--port", str(port), "--link-port",
                 str(link_port), "--link-workers", str(args.link_workers)],
                env=env, stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
        base = f"http://127.0.0.1:{port}"
        link_base = base if args.link_workers == 0 else f"http://127.0.0.1:{link_port}"
        link_url = link_base.replace("http://", "ws://") + "/api/v1/robot/link"
        try:
            wait_for_health(base, server)
            if args.link_workers:
                wait_for_health(link_base, server)
            print(f"helrr serve, {args.link_workers} link worker(s) "
                  f"({'the link in the API process' if not args.link_workers else 'apart'}), "
                  f"{db_url.split(':')[0]}; {os.cpu_count()} CPUs shared with this bench; "
                  f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip
            pids = [server.pid, *link_worker_pids(base)]
            for count in args.robots:
                before = cpu_seconds(pids)
                measure(args, (base, link_url, db_url), paths, token, count)
                print(f"  backend CPU: {cpu_seconds(pids) - before:.1f} s "
                      f"(API + link workers) for {args.duration:g} s")  # fmt: skip
        finally:
            server.terminate()
            server.wait(timeout=30)


if __name__ == "__main__":
    main()
