"""A default ``helrr up`` MOTomed session on a loaded machine: does it run without a fault?

Starts ``helrr up`` in a fresh data directory (no UI build), signs in as the demo admin, plans
a session with the web form's defaults (MOTomed circle, 600 s active, 2 ms period, the
simulated robot), starts it, and runs ``--busy`` CPU-bound processes at normal priority (one
per core by default) until the session ends. Prints the count of faults, of deadline warnings
(the simulator's missed-deadline streaks: recorded, the session goes on), of pauses, the final
status and reason, whether the telemetry is complete, and the load average before, during and
after. Exit status 1 when the session faulted or did not complete.

``--idle-minutes M`` first leaves the controller idle (robot ready, no session) for M minutes,
the busy processes already running, and reports what the loop logged meanwhile (safety
events and deadline warnings, from ``helrr up``'s log) and every robot state the link showed
(polled each second): an idle controller must stay ``ready`` with zero deadline faults.
``--minutes 0`` skips the session.

    .venv/bin/python bench/bench_up_under_load.py [--minutes 10] [--busy 2] [--idle-minutes 0]

The processes it starts are in their own process groups with PR_SET_PDEATHSIG: they end with
the bench, even when it is killed.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

HELRR = str(Path(sys.executable).with_name("helrr"))
FAULT_KINDS_OK = {"deadline_warning"}


def _die_with_parent() -> None:
    os.setpgrp()
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def watch_idle(call: Any, robot_id: int, minutes: float, log_path: Path) -> dict[str, Any]:
    """The idle controller for ``minutes``: the robot states its link showed (polled each
    second) and the safety events the loop logged meanwhile, by kind."""
    logged_before = log_path.stat().st_size
    states: Counter[str] = Counter()
    started = time.monotonic()
    mid_load = ""
    while time.monotonic() - started < minutes * 60.0:
        states[call("GET", f"/robots/{robot_id}/link")["state"]] += 1
        if not mid_load and time.monotonic() - started > minutes * 30.0:
            mid_load = load()
        time.sleep(1.0)
    with log_path.open("rb") as log:
        log.seek(logged_before)
        logged = log.read().decode(errors="replace")
    kinds = Counter(re.findall(r"safety (\w+):", logged))
    return {
        "idle_minutes": minutes,
        "states_seen": sorted(states),
        "state_polls": dict(states),
        "faults": sum(n for kind, n in kinds.items() if kind not in FAULT_KINDS_OK),
        "deadline_warnings": kinds.get("deadline_warning", 0),
        "safety_events_logged": dict(kinds),
        "load_average_mid": mid_load,
        "load_average_end": load(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="active duration (10)")
    parser.add_argument("--busy", type=int, default=2, help="busy processes (2)")
    parser.add_argument("--idle-minutes", type=float, default=0.0,
                        help="idle controller before the session, minutes (0)")  # fmt: skip
    args = parser.parse_args()
    data = Path(tempfile.mkdtemp(prefix="helrr-bench-up-"))
    port, view = free_port(), free_port()
    log = (data / "up.log").open("wb")
    up = subprocess.Popen(
        [HELRR, "up", "--data-dir", str(data), "--port", str(port), "--view-port", str(view),
         "--no-build"], stdout=subprocess.PIPE, stderr=log,
        preexec_fn=_die_with_parent,  # noqa: PLW1509 (the bench starts no threads)
    )  # fmt: skip
    busy: list[subprocess.Popen[bytes]] = []
    try:
        assert up.stdout is not None
        password = None
        deadline = time.monotonic() + 120
        while password is None and time.monotonic() < deadline:
            line = up.stdout.readline().decode()
            if not line and up.poll() is not None:
                raise SystemExit(f"helrr up exited: see {data / 'up.log'}")
            found = re.search(r"demo admin: admin / (\S+)", line)
            if found:
                password = found.group(1)
        if password is None:
            raise SystemExit("no demo admin password printed")
        api = httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1", timeout=30)
        for _ in range(600):
            try:
                if api.get("/health").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        login = {"username": "admin", "password": password}
        api.post("/auth/login", json=login).raise_for_status()
        api.headers["X-CSRF-Token"] = api.cookies["helrr_csrf"]

        def call(method: str, path: str, **kw: Any) -> Any:
            response = api.request(method, path, **kw)
            if response.status_code >= 400:
                raise SystemExit(f"{method} {path}: {response.status_code} {response.text}")
            return response.json() if response.content else None

        robot = next(r for r in call("GET", "/robots")["items"] if r["name"] == "sim-1")
        for _ in range(600):
            link = call("GET", f"/robots/{robot['id']}/link")
            if link["online"] and link["state"] == "ready":
                break
            time.sleep(0.2)
        else:
            raise SystemExit(f"the robot never came up ready: {link}")
        print(f"load average before: {load()}", flush=True)
        busy = [
            subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             preexec_fn=_die_with_parent)  # noqa: PLW1509 (no threads here)
            for _ in range(args.busy)
        ]  # fmt: skip
        if args.idle_minutes > 0:
            idle = watch_idle(call, robot["id"], args.idle_minutes, data / "up.log")
            idle["command"] = " ".join(sys.argv)
            idle["busy_processes"] = args.busy
            print(json.dumps(idle, indent=2), flush=True)
            if args.minutes <= 0:
                return 0 if idle["faults"] == 0 and idle["states_seen"] == ["ready"] else 1
        subject = call("POST", "/subjects", json={"code": f"BENCH-{int(time.time())}"})
        session = call("POST", "/sessions", json={
            "subject_id": subject["id"], "robot_id": robot["id"], "mode": "motomed",
            "direction": "ccw", "trajectory": {"kind": "circle"},
            "duration_s": args.minutes * 60.0, "period_s": 0.002, "synthetic": True,
        })  # fmt: skip
        sid = session["id"]
        started = time.monotonic()
        call("POST", f"/sessions/{sid}/start")
        mid_load = ""
        status = "running"
        while status in ("running", "paused"):
            time.sleep(5.0)
            status = call("GET", f"/sessions/{sid}")["status"]
            if not mid_load and time.monotonic() - started > args.minutes * 30.0:
                mid_load = load()
            if time.monotonic() - started > args.minutes * 60.0 + 120.0:
                break
        elapsed = time.monotonic() - started
        during = load()
        for process in busy:
            process.kill()
        events = call("GET", f"/sessions/{sid}/safety-events")["items"]
        kinds = Counter(e["kind"] for e in events)
        row = call("GET", f"/sessions/{sid}")
        for _ in range(60):
            summary = call("GET", f"/sessions/{sid}/summary")
            if summary.get("summary") is not None:
                break
            time.sleep(1.0)
        faults = sum(n for kind, n in kinds.items() if kind not in FAULT_KINDS_OK)
        report = {
            "command": " ".join(sys.argv),
            "busy_processes": args.busy,
            "minutes": args.minutes,
            "elapsed_s": round(elapsed, 1),
            "status": row["status"],
            "summary_reason": (summary.get("summary") or {}).get("reason"),
            "faults": faults,
            "deadline_warnings": kinds.get("deadline_warning", 0),
            "safety_events": dict(kinds),
            "telemetry_complete": row.get("telemetry_complete"),
            "load_average_mid": mid_load,
            "load_average_end": during,
        }
        print(json.dumps(report, indent=2), flush=True)
        return 0 if faults == 0 and row["status"] == "completed" else 1
    finally:
        for process in busy:
            process.kill()
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
        log.close()


if __name__ == "__main__":
    raise SystemExit(main())
