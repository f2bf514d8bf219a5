"""CSV (and zip, JSON) export of a 10-minute 500 Hz session: 300,000 samples, 6,000 chunks.

Prints, per database, the time to export and the memory it took:
- ``iter_csv`` alone (the generator the route streams), with its tracemalloc peak;
- ``GET /api/v1/sessions/{id}/export.csv`` streamed through the app (TestClient, body read and
  discarded piece by piece), timed; then again under tracemalloc for the peak of Python
  allocations, and with the process RSS sampled every 5 ms for its peak above the start;
- the same for ``export.zip`` (the subject's bundle: this session's CSV deflated, plus JSON);
- ``export.csv`` and ``export.zip`` as a browser meets them: ``helrr serve`` (uvicorn) in a
  process of its own on the same database, the body downloaded over HTTP by this process, best
  and median of ``--runs`` downloads. TestClient runs the app and the client in one process
  and one GIL, which a real server does not; the 2 s target is this figure.
Memory must stay bounded by the chunk size: a few stored chunks and one ~64 KiB text piece,
not the session (whose CSV is ~100 MB).

The session is written with the store's own codec (validate, checksum, compress) in bulk,
then sealed as the summary route does; the ingest path itself is bench_ingest's subject.

    .venv/bin/python bench/bench_export.py [--samples N] [--db sqlite|postgres|both]
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import sqlalchemy as sa
from backend_bench_db import (
    add_api_token,
    add_database_arguments,
    add_people,
    kinds,
    make_bench_app,
    new_session_row,
    reachable,
    session_factory,
    telemetry_arrays,
    temporary_database,
)
from fastapi.testclient import TestClient

from backend.exports import iter_csv
from backend.models import TelemetryChunk
from backend.telemetry_store import (
    CODEC_V1,
    Expected,
    RawChunk,
    arrays_to_columns,
    chunk_checksum,
    encode_raw,
    iter_samples,
    seal_session,
    validate_chunk,
)
from controller.telemetry import COLUMN_NAMES

SAMPLES_PER_CHUNK = 50
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


def _rss_bytes() -> int:
    with open("/proc/self/statm", encoding="ascii") as handle:
        return int(handle.read().split()[1]) * PAGE_BYTES


class RssSampler:
    """Peak resident set size above the start, sampled every ``interval_s`` in a thread."""

    def __init__(self, interval_s: float = 0.005) -> None:
        self.interval_s = interval_s
        self.start = _rss_bytes()
        self.peak = self.start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(self.interval_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def _fill(factory: Callable[..., object], n_samples: int) -> tuple[int, int, str]:
    """A completed, sealed session of ``n_samples``; returns its id, subject id and API token."""
    now = dt.datetime.now(dt.UTC)
    with factory() as db:  # type: ignore[attr-defined]
        therapist, (subject,) = add_people(db, n_subjects=1)
        token = add_api_token(db, therapist)
        row = new_session_row(subject, therapist, None, status="completed", started=now)
        db.add(row)
        db.commit()
        n_chunks = -(-n_samples // SAMPLES_PER_CHUNK)
        batch: list[dict[str, object]] = []
        for seq in range(n_chunks):
            first = seq * SAMPLES_PER_CHUNK
            n = min(SAMPLES_PER_CHUNK, n_samples - first)
            raw = validate_chunk(
                RawChunk(seq, first, n, arrays_to_columns(telemetry_arrays(first, n)))
            )
            batch.append({"session_id": row.id, "seq": seq, "first_tick": first,
                          "n_samples": n, "codec": CODEC_V1, "data": encode_raw(raw),
                          "checksum": chunk_checksum(raw), "received_at": now})  # fmt: skip
            if len(batch) == 500 or seq == n_chunks - 1:
                db.execute(sa.insert(TelemetryChunk), batch)
                batch = []
        row.n_samples, row.first_tick, row.last_tick = n_samples, 0, n_samples - 1
        row.summary = {"telemetry_sent": {"first_tick": 0, "last_tick": n_samples - 1,
                                          "n_samples": n_samples}}  # fmt: skip
        result = seal_session(db=db, session=row, expected=Expected(0, n_samples - 1, n_samples))
        db.commit()
        assert result.complete, result.problems
        return row.id, subject.id, token


def _mib(n_bytes: float) -> str:
    return f"{n_bytes / 2**20:7.2f} MiB"


def _download(client: TestClient, url: str) -> int:
    total = 0
    with client.stream("GET", url) as response:
        if response.status_code != 200:
            raise SystemExit(f"{url}: {response.status_code} {response.read()[:300]!r}")
        for piece in response.iter_bytes():
            total += len(piece)
    return total


def _repr_rows(block: dict[str, Any]) -> str:
    texts = [list(map(repr, block[name].tolist())) for name in COLUMN_NAMES]
    return "".join(",".join(row) + "\n" for row in zip(*texts, strict=True))


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _served_downloads(
    url: str, data_dir: Path, token: str, *, session_id: int, subject_id: int, runs: int
) -> dict[str, list[float]]:
    """Download times through ``helrr serve`` in a process of its own, per export."""
    port = _free_port()
    env = {**os.environ, "HELRR_DATABASE_URL": url, "HELRR_DATA_DIR": str(data_dir),
           "HELRR_ENVIRONMENT": "development", "HELRR_LINK_GRACE_S": "86400"}  # fmt: skip
    server = subprocess.Popen(
        [sys.executable, "-m", "helrr", "serve", "--port", str(port), "--link-workers", "0"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"},
                          timeout=60.0) as client:  # fmt: skip
            deadline = time.monotonic() + 60.0
            while True:
                try:
                    if client.get("/api/v1/health").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if server.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"helrr serve did not start: {server.stderr.read()[-2000:]!r}"
                                     if server.stderr else "helrr serve did not start")  # fmt: skip
                time.sleep(0.1)
            times: dict[str, list[float]] = {"export.csv": [], "export.zip": []}
            for _ in range(runs):
                for label, path in (
                    ("export.csv", f"/api/v1/sessions/{session_id}/export.csv"),
                    ("export.zip", f"/api/v1/subjects/{subject_id}/export.zip"),
                ):
                    start = time.perf_counter()
                    with client.stream("GET", path) as response:
                        if response.status_code != 200:
                            raise SystemExit(f"{path}: {response.status_code}")
                        for _piece in response.iter_raw():
                            pass
                    times[label].append(time.perf_counter() - start)
            return times
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def bench(
    kind: str, postgres_url: str, n_samples: int, *, baseline: bool = False, runs: int = 5
) -> None:
    if not reachable(kind, postgres_url):  # type: ignore[arg-type]
        return
    with temporary_database(kind, postgres_url) as (url, data_dir):  # type: ignore[arg-type]
        factory = session_factory(url)
        start = time.perf_counter()
        session_id, subject_id, token = _fill(factory, n_samples)
        print(f"{kind}: {n_samples} samples in {-(-n_samples // SAMPLES_PER_CHUNK)} chunks "
              f"(written in {time.perf_counter() - start:.1f} s)")  # fmt: skip

        with factory() as db:
            start, cpu = time.perf_counter(), time.process_time()
            size = sum(len(piece) for piece in iter_csv(db=db, session_id=session_id))
            elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
            tracemalloc.start()
            sum(len(piece) for piece in iter_csv(db=db, session_id=session_id))
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            print(
                f"  iter_csv     {elapsed:6.2f} s  {n_samples / elapsed:9.0f} rows/s  "
                f"CSV {_mib(size)}   tracemalloc peak {_mib(peak)}   CPU {cpu:.2f} s"
            )
            cpu = time.process_time()
            for _block in iter_samples(db=db, session_id=session_id):
                pass
            print(f"    of which reading and inflating the chunks: CPU "
                  f"{time.process_time() - cpu:.2f} s")  # fmt: skip
            if baseline:
                cpu = time.process_time()
                size = sum(
                    len(_repr_rows(block)) for block in iter_samples(db=db, session_id=session_id)
                )
                print(f"  yardstick: the same rows with repr per value (the formatter before "
                      f"the numpy blocks): CPU {time.process_time() - cpu:.2f} s, "
                      f"{_mib(size)}")  # fmt: skip

        app = make_bench_app(url, data_dir)
        with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as client:
            for label, path in (
                ("export.csv", f"/api/v1/sessions/{session_id}/export.csv"),
                ("export.zip", f"/api/v1/subjects/{subject_id}/export.zip"),
                ("export.json", f"/api/v1/sessions/{session_id}/export.json"),
            ):
                start = time.perf_counter()
                size = _download(client, path)
                elapsed = time.perf_counter() - start
                with RssSampler() as rss:
                    tracemalloc.start()
                    _download(client, path)
                    peak = tracemalloc.get_traced_memory()[1]
                    tracemalloc.stop()
                print(
                    f"  {label:12s} {elapsed:6.2f} s  body {_mib(size)}   tracemalloc peak "
                    f"{_mib(peak)}   RSS peak above start {_mib(rss.peak - rss.start)}"
                )
        served = _served_downloads(
            url, data_dir, token, session_id=session_id, subject_id=subject_id, runs=runs
        )
        for label, times in served.items():
            ordered = sorted(times)
            print(f"  served {label:12s} best {ordered[0]:5.2f} s  median "
                  f"{ordered[len(ordered) // 2]:5.2f} s  over {len(ordered)} downloads "
                  f"(helrr serve, HTTP on the loopback)")  # fmt: skip
        factory.kw["bind"].dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=300_000, help="session length (samples)")
    parser.add_argument(
        "--baseline", action="store_true", help="also time repr per value, the old formatter"
    )
    parser.add_argument(
        "--runs", type=int, default=5, help="downloads per export through helrr serve"
    )
    add_database_arguments(parser)
    args = parser.parse_args()
    # The robot-link hub warns about robots without a link; that is not this benchmark's topic.
    logging.getLogger("backend.link").setLevel(logging.ERROR)
    for kind in kinds(args):
        bench(kind, args.postgres_url, args.samples, baseline=args.baseline, runs=args.runs)


if __name__ == "__main__":
    main()
