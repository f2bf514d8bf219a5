"""Telemetry ingest rate through the real ingest path, on SQLite and PostgreSQL.

Figures per database, each on fresh running sessions:
- **HTTP**: ``helrr serve`` (uvicorn, one worker) in a subprocess, and ``--robots`` clients
  (threads with keep-alive connections, one session each, as that many robots would) posting
  ``POST /api/v1/robot/sessions/{id}/telemetry`` with their robot token: JSON with base64
  columns, through auth, validation, the store and its commit;
- **store**: ``backend.telemetry_store.ingest_chunk`` alone, in this process (validate,
  checksum, compress, neighbour lookup, insert, counters, commit): what the robot link's
  WebSocket handler calls for every chunk.
Chunks are the controller's: 50 samples (100 ms at 500 Hz). One robot produces 500 samples/s;
the target is at least 20 robots' worth (10,000 samples/s) on SQLite. SQLite runs as the app
configures it (WAL, synchronous=FULL: every commit is flushed to disk). The process CPU time per
chunk of the store figure (the database server's CPU not included) stays meaningful on a busy
machine, where the wall-clock figures do not.

    .venv/bin/python bench/bench_ingest.py [--chunks N] [--robots N] [--db sqlite|postgres|both]
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
import logging
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
from backend_bench_db import (
    add_database_arguments,
    add_people,
    add_robot,
    kinds,
    new_session_row,
    reachable,
    session_factory,
    telemetry_arrays,
    temporary_database,
)

from backend.models import TrainingSession
from backend.telemetry_store import RawChunk, arrays_to_columns, ingest_chunk

SAMPLES_PER_CHUNK = 50
ROBOT_RATE_SAMPLES_S = 500.0
REPO = Path(__file__).resolve().parent.parent


def _chunks(n_chunks: int) -> list[RawChunk]:
    return [
        RawChunk(seq, seq * SAMPLES_PER_CHUNK, SAMPLES_PER_CHUNK,
                 arrays_to_columns(telemetry_arrays(seq * SAMPLES_PER_CHUNK,
                                                    SAMPLES_PER_CHUNK)))
        for seq in range(n_chunks)
    ]  # fmt: skip


def _body(chunk: RawChunk) -> dict[str, Any]:
    return {
        "seq": chunk.seq,
        "first_tick": chunk.first_tick,
        "n_samples": chunk.n_samples,
        "columns": {k: base64.b64encode(v).decode("ascii") for k, v in chunk.columns.items()},
    }


def _report(label: str, durations_s: list[float], wall_s: float, cpu_s: float | None) -> None:
    rate = len(durations_s) * SAMPLES_PER_CHUNK / wall_s
    ordered = sorted(durations_s)
    p50 = statistics.median(ordered) * 1e3
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] * 1e3
    cpu = "" if cpu_s is None else f"  CPU {cpu_s / len(durations_s) * 1e3:5.2f} ms/chunk"
    print(
        f"  {label:14s} {rate:8.0f} samples/s = {rate / ROBOT_RATE_SAMPLES_S:5.1f} robots"
        f"   per chunk p50 {p50:6.2f} ms  p99 {p99:6.2f} ms{cpu}   ({len(durations_s)} chunks)"
    )


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _start_server(url: str, data_dir: Path, port: int) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "DATABASE_URL": url,
        "HELRR_DATA_DIR": str(data_dir),
        # These robots upload over REST, with no link: the hub must not abort their sessions.
        "HELRR_LINK_GRACE_S": str(24 * 3600),
    }
    server = subprocess.Popen(
        [str(Path(sys.executable).parent / "helrr"), "serve", "--port", str(port)],
        env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1.0).status_code == 200:
                return server
        except httpx.TransportError:
            time.sleep(0.2)
        if server.poll() is not None:
            raise SystemExit(f"server exited: {server.stderr.read().decode()[-2000:]}")  # type: ignore[union-attr]
    server.kill()
    raise SystemExit("server did not answer within 30 s")


def _http(base: str, token: str, session_ids: list[int], bodies: list[dict[str, Any]]) -> None:
    durations: list[float] = []
    lock = threading.Lock()
    errors: list[str] = []

    def robot(session_id: int) -> None:
        mine: list[float] = []
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}) as http:
            for body in bodies:
                start = time.perf_counter()
                response = http.post(f"/api/v1/robot/sessions/{session_id}/telemetry", json=body)
                mine.append(time.perf_counter() - start)
                if response.status_code != 201:
                    errors.append(f"{response.status_code} {response.text[:200]}")
                    return
        with lock:
            durations.extend(mine)

    threads = [threading.Thread(target=robot, args=(sid,)) for sid in session_ids]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - start
    if errors:
        raise SystemExit(f"ingest failed: {errors[0]}")
    _report(f"HTTP x{len(session_ids)} robots", durations, wall, None)


def bench(kind: str, postgres_url: str, n_chunks: int, n_robots: int) -> None:
    if not reachable(kind, postgres_url):  # type: ignore[arg-type]
        return
    chunks = _chunks(n_chunks)
    bodies = [_body(chunk) for chunk in chunks]
    with temporary_database(kind, postgres_url) as (url, data_dir):  # type: ignore[arg-type]
        factory = session_factory(url)
        now = dt.datetime.now(dt.UTC)
        with factory() as db:
            therapist, (subject,) = add_people(db, n_subjects=1)
            robot, token = add_robot(db)
            rows = [
                new_session_row(subject, therapist, robot, status="running", started=now)
                for _ in range(n_robots + 1)
            ]
            db.add_all(rows)
            db.commit()
            ids = [row.id for row in rows]
        print(f"{kind}:")
        port = _free_port()
        server = _start_server(url, data_dir, port)
        try:
            _http(f"http://127.0.0.1:{port}", token, ids[:-1], bodies)
        finally:
            server.terminate()
            server.wait(timeout=30)
        with factory() as db:
            row = db.get(TrainingSession, ids[-1])
            assert row is not None
            durations = []
            cpu_start = time.process_time()
            wall_start = time.perf_counter()
            for chunk in chunks:
                start = time.perf_counter()
                ingest_chunk(db=db, session=row, chunk=chunk)
                durations.append(time.perf_counter() - start)
            wall = time.perf_counter() - wall_start
            _report("store", durations, wall, time.process_time() - cpu_start)
        factory.kw["bind"].dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunks", type=int, default=1000, help="chunks per robot (50 samples)")
    parser.add_argument("--robots", type=int, default=4, help="concurrent HTTP clients")
    add_database_arguments(parser)
    args = parser.parse_args()
    logging.getLogger("backend.link").setLevel(logging.ERROR)
    for kind in kinds(args):
        bench(kind, args.postgres_url, args.chunks, args.robots)


if __name__ == "__main__":
    main()
