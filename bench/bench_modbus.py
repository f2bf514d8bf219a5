"""Round-trip latency of one control cycle over Modbus TCP: ``read()`` then ``command()``.

Starts the device simulator (``python -m controller.robot.device_sim``) in its own process on a
free loopback port, unless ``--port`` names a device that is already running, then times N
cycles of the driver (``ModbusRobot``): the state read (function code 04, 30 words) and the
velocity command with its heartbeat (function code 16, 7 words), back to back as fast as they
go, and again paced at the control period. Prints percentiles in µs.

    .venv/bin/python bench/bench_modbus.py [--cycles N] [--period-ms T] [--host H --port P]
"""

from __future__ import annotations

import argparse
import asyncio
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


def percentiles(samples_s: list[float]) -> str:
    ordered = sorted(samples_s)

    def at(q: float) -> float:
        return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))] * 1e6

    return (
        f"median {statistics.median(ordered) * 1e6:7.0f}  p90 {at(0.90):7.0f}  "
        f"p99 {at(0.99):7.0f}  max {ordered[-1] * 1e6:7.0f} µs"
    )


async def measure(host: str, port: int, cycles: int, period_s: float) -> None:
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
    print(f"back to back, {cycles} cycles")
    print(f"  read()            {percentiles(reads)}")
    print(f"  command()         {percentiles(writes)}")
    print(f"  read + command    {percentiles(pairs)}")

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
            asyncio.run(measure("127.0.0.1", port, args.cycles, args.period_ms / 1e3))
        finally:
            process.terminate()
            process.wait(timeout=10.0)


if __name__ == "__main__":
    main()
