"""Round-trip latency of one control cycle over Modbus TCP: ``read()`` then ``command()``.

Starts the device simulator (``python -m controller.robot.device_sim``) in its own process on a
free loopback port, unless ``--port`` names a device that is already running, then times N
cycles of the driver (``ModbusRobot``): the state read (function code 04, 30 words) and the
velocity command with its heartbeat (function code 16, 7 words), back to back as fast as they
go, and again paced at the control period. Prints percentiles in µs, and the CPU time both
processes spend per cycle (a figure that, unlike the latencies, does not depend much on what
else the machine is doing).

    .venv/bin/python bench/bench_modbus.py [--cycles N] [--period-ms T] [--host H --port P]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from controller.device import load_default_device
from controller.robot.modbus import ModbusRobot


def start_simulator(directory: Path) -> tuple[subprocess.Popen[bytes], int]:
    port_file = directory / "port"
    process = subprocess.Popen(
        [sys.executable, "-m", "controller.robot.device_sim", "--port", "0",
         "--port-file", str(port_file)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 30.0
    while not port_file.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise SystemExit("the device simulator did not start")
        time.sleep(0.02)
    return process, int(port_file.read_text(encoding="utf-8"))


def process_cpu_s(pid: int | None) -> float:
    """User + system CPU time of process ``pid`` (None: this process), s (Linux /proc)."""
    if pid is None:
        return time.process_time()
    fields = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8").rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentiles(samples_s: list[float]) -> str:
    ordered = sorted(samples_s)

    def at(q: float) -> float:
        return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))] * 1e6

    return (
        f"median {statistics.median(ordered) * 1e6:7.0f}  p90 {at(0.90):7.0f}  "
        f"p99 {at(0.99):7.0f}  max {ordered[-1] * 1e6:7.0f} µs"
    )


async def measure(
    host: str, port: int, cycles: int, period_s: float, device_pid: int | None = None
) -> None:
    robot = ModbusRobot(load_default_device(), host, port, timeout_s=0.5)
    await robot.connect()
    await robot.enable()
    command = (1.0, 0.0, -1.0)
    for _ in range(200):  # warm up the connection and both processes
        await robot.read()
        await robot.command(command)

    reads: list[float] = []
    writes: list[float] = []
    pairs: list[float] = []
    cpu_client_s = process_cpu_s(None)
    cpu_device_s = process_cpu_s(device_pid) if device_pid is not None else 0.0
    wall_s = time.perf_counter()
    for _ in range(cycles):
        t0 = time.perf_counter()
        await robot.read()
        t1 = time.perf_counter()
        await robot.command(command)
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        pairs.append(t2 - t0)
        command = (-command[0], 0.0, -command[2])
    wall_s = time.perf_counter() - wall_s
    cpu_client_s = process_cpu_s(None) - cpu_client_s
    print(f"back to back, {cycles} cycles")
    print(f"  read()            {percentiles(reads)}")
    print(f"  command()         {percentiles(writes)}")
    print(f"  read + command    {percentiles(pairs)}")
    print(f"  CPU per cycle: driver {cpu_client_s / cycles * 1e6:.0f} µs", end="")
    if device_pid is not None:
        cpu_device_s = process_cpu_s(device_pid) - cpu_device_s
        # The simulator also runs its 2 ms physics tick meanwhile; that share is included.
        print(f", device simulator {cpu_device_s / cycles * 1e6:.0f} µs", end="")
    print(f" (over {wall_s:.2f} s of wall time)")

    paced: list[float] = []
    overruns = 0
    deadline = time.perf_counter()
    for _ in range(cycles):
        deadline += period_s
        t0 = time.perf_counter()
        await robot.read()
        await robot.command(command)
        elapsed = time.perf_counter() - t0
        paced.append(elapsed)
        if elapsed > period_s:
            overruns += 1
        await asyncio.sleep(max(0.0, deadline - time.perf_counter()))
    print(f"paced at {period_s * 1e3:g} ms (asyncio.sleep), {cycles} cycles")
    print(f"  read + command    {percentiles(paced)}")
    print(f"  cycles longer than the period: {overruns} ({100 * overruns / cycles:.2f} %)")
    await robot.disable()
    await robot.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=2000)
    parser.add_argument("--period-ms", type=float, default=2.0)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, help="an already running device (default: start one)")
    args = parser.parse_args()
    if args.port is not None:
        asyncio.run(measure(args.host, args.port, args.cycles, args.period_ms / 1e3))
        return
    with tempfile.TemporaryDirectory() as directory:
        process, port = start_simulator(Path(directory))
        try:
            print(f"device simulator on 127.0.0.1:{port} (separate process)")
            asyncio.run(measure("127.0.0.1", port, args.cycles, args.period_ms / 1e3, process.pid))
        finally:
            process.terminate()
            process.wait(timeout=10.0)


if __name__ == "__main__":
    main()
