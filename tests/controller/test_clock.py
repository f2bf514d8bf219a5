from __future__ import annotations

import asyncio
import logging
import math
import os
import sys
import time

import pytest

from controller import clock as clock_module
from controller.clock import Clock, RealClock, SimClock, TimerFd, request_realtime_priority


async def test_sim_clock_jumps_to_deadline_and_never_goes_back() -> None:
    clock = SimClock(start_s=5.0)
    assert clock.now() == 5.0
    await clock.sleep_until(5.25)
    assert clock.now() == 5.25
    await clock.sleep_until(1.0)
    assert clock.now() == 5.25
    clock.advance(0.75)
    assert clock.now() == 6.0


def test_sim_clock_rejects_negative_or_nan_advance() -> None:
    clock = SimClock()
    with pytest.raises(ValueError, match="dt_s"):
        clock.advance(-1.0)
    with pytest.raises(ValueError, match="dt_s"):
        clock.advance(float("nan"))


async def test_sim_clock_yields_once_per_sleep_so_other_tasks_run() -> None:
    clock = SimClock()
    seen: list[float] = []

    async def other() -> None:
        seen.append(clock.now())

    task = asyncio.create_task(other())
    await clock.sleep_until(0.002)
    assert seen == [0.002]
    await task


async def test_sim_clock_yields_at_the_next_sleep_whenever_another_task_is_ready() -> None:
    clock = SimClock(idle_yield_every=1000)
    seen: list[float] = []

    async def other() -> None:
        for _ in range(3):
            seen.append(clock.now())
            await asyncio.sleep(0)

    task = asyncio.create_task(other())
    for k in range(1, 4):
        await clock.sleep_until(k * 0.002)
    assert seen == [0.002, 0.004, 0.006]
    await task


async def test_sim_clock_with_nothing_ready_yields_only_every_n_sleeps() -> None:
    clock = SimClock(idle_yield_every=5)
    fired: list[bool] = []
    # A due timer is not ready until the event loop polls it, which only a yield lets it do.
    asyncio.get_running_loop().call_later(0.0, lambda: fired.append(True))
    polled_after: list[bool] = []
    for k in range(1, 12):
        await clock.sleep_until(k * 0.002)
        polled_after.append(bool(fired))
    assert polled_after[:4] == [False] * 4  # the first four sleeps did not yield
    assert polled_after[5]  # the fifth yielded (its callback ran by the sixth at the latest)
    assert clock.now() == pytest.approx(0.022)


async def test_sim_clock_yields_every_sleep_on_a_loop_without_a_ready_queue(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    yields = 0
    real_sleep = asyncio.sleep

    async def counting_sleep(delay: float) -> None:
        nonlocal yields
        yields += 1
        await real_sleep(delay)

    class OpaqueLoop:
        """Stands for an event loop that keeps its ready queue to itself (e.g. uvloop)."""

        def is_running(self) -> bool:
            return True

    monkeypatch.setattr(clock_module.asyncio, "get_running_loop", OpaqueLoop)
    monkeypatch.setattr(clock_module.asyncio, "sleep", counting_sleep)
    clock = SimClock()
    for k in range(1, 8):
        await clock.sleep_until(k * 0.002)
    assert yields == 7


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_sim_clock_refuses_a_bad_idle_yield_count(bad: object) -> None:
    with pytest.raises(ValueError, match="idle_yield_every"):
        SimClock(idle_yield_every=bad)  # type: ignore[arg-type]


def test_clocks_satisfy_the_protocol() -> None:
    real = RealClock()
    try:
        assert isinstance(SimClock(), Clock)
        assert isinstance(real, Clock)
    finally:
        real.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux only")
async def test_timerfd_clock_never_wakes_before_the_deadline() -> None:
    clock = RealClock()
    try:
        assert clock.mode == "timerfd+spin"
        for _ in range(20):
            deadline = clock.now() + 0.002
            await clock.sleep_until(deadline)
            assert clock.now() >= deadline
    finally:
        clock.close()


@pytest.mark.parametrize("spin_s", [0.0, 0.001])
async def test_sleep_fallback_never_wakes_before_the_deadline(spin_s: float) -> None:
    clock = RealClock(use_timerfd=False, spin_s=spin_s)
    assert clock.mode == ("sleep+spin" if spin_s else "sleep")
    for _ in range(10):
        deadline = clock.now() + 0.002
        await clock.sleep_until(deadline)
        assert clock.now() >= deadline


async def test_real_clock_past_deadline_returns_at_once() -> None:
    clock = RealClock()
    try:
        before = time.monotonic()
        await clock.sleep_until(before - 1.0)
        assert time.monotonic() - before < 0.5
    finally:
        clock.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux only")
async def test_cancelled_sleep_disarms_the_timer() -> None:
    clock = RealClock()
    try:
        task = asyncio.create_task(clock.sleep_until(clock.now() + 10.0))
        await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        # The clock is reusable after a cancellation and the old deadline never fires.
        deadline = clock.now() + 0.003
        await clock.sleep_until(deadline)
        assert clock.now() >= deadline
    finally:
        clock.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux only")
def test_timerfd_rearm_resets_the_expiry_count() -> None:
    timer = TimerFd()
    try:
        timer.arm(time.monotonic() - 1.0)
        time.sleep(0.001)
        timer.arm(time.monotonic() + 10.0)
        assert timer.consume() == 0
        timer.arm(time.monotonic())
        time.sleep(0.001)
        assert timer.consume() == 1
    finally:
        timer.close()
        timer.close()


def test_missing_timerfd_falls_back_with_a_warning(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def unavailable() -> TimerFd:
        raise OSError(38, "no timerfd here")

    monkeypatch.setattr(clock_module, "TimerFd", unavailable)
    with caplog.at_level(logging.WARNING, logger="controller.clock"):
        clock = RealClock()
    assert clock.mode == "sleep+spin"
    assert "timerfd unavailable" in caplog.text


def test_real_clock_rejects_negative_spin() -> None:
    with pytest.raises(ValueError, match="spin_s"):
        RealClock(spin_s=-0.001)


def test_realtime_priority_refused_warns_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(pid: int, policy: int, param: os.sched_param) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(clock_module, "_realtime_warned", False)
    with caplog.at_level(logging.WARNING, logger="controller.clock"):
        assert request_realtime_priority() is False
        assert request_realtime_priority() is False
    assert caplog.text.count("SCHED_FIFO") == 1


def test_realtime_priority_granted(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int, int]] = []

    def grant(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append((pid, policy, param.sched_priority))

    monkeypatch.setattr(os, "sched_setscheduler", grant)
    assert request_realtime_priority(42) is True
    assert calls == [(0, os.SCHED_FIFO, 42)]


def test_sim_clock_follows_a_new_event_loop() -> None:
    # One clock, two event loops one after the other: each sleep sees its own loop's tasks.
    clock = SimClock(idle_yield_every=1000)

    async def session(start_s: float) -> list[float]:
        seen: list[float] = []

        async def other() -> None:
            seen.append(clock.now())

        task = asyncio.create_task(other())
        await clock.sleep_until(start_s + 0.002)
        await task
        return seen

    assert asyncio.run(session(0.0)) == [0.002]
    assert asyncio.run(session(1.0)) == [1.002]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux only")
@pytest.mark.parametrize("spin_s", [0.0, 0.0005, 0.0015])
async def test_timerfd_is_armed_the_spin_window_before_the_deadline(spin_s: float) -> None:
    clock = RealClock(spin_s=spin_s)
    assert clock.mode == ("timerfd+spin" if spin_s else "timerfd")
    timer = clock._timer
    assert timer is not None
    armed: list[float] = []
    arm = timer.arm

    def recording_arm(deadline_s: float) -> None:
        armed.append(deadline_s)
        arm(deadline_s)

    timer.arm = recording_arm  # type: ignore[method-assign]
    try:
        deadline = clock.now() + 0.005
        await clock.sleep_until(deadline)
        assert clock.now() >= deadline
        assert armed == [deadline - spin_s]
        if spin_s == 0.0:
            assert clock.spun_s == 0.0
    finally:
        clock.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux only")
async def test_a_deadline_inside_the_spin_window_is_spun_for_without_the_timer() -> None:
    clock = RealClock(spin_s=0.05)
    timer = clock._timer
    assert timer is not None

    def refuse(deadline_s: float) -> None:
        raise AssertionError("the timer must not be armed inside the spin window")

    timer.arm = refuse  # type: ignore[method-assign]
    try:
        deadline = clock.now() + 0.003
        await clock.sleep_until(deadline)
        assert clock.now() >= deadline
        assert clock.spun_s > 0.0
    finally:
        clock.close()


async def test_sleep_fallback_sleeps_until_the_spin_window(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = RealClock(use_timerfd=False, spin_s=0.004)
    slept: list[float] = []
    real_sleep = asyncio.sleep

    async def recording_sleep(delay: float) -> None:
        slept.append(delay)
        await real_sleep(delay)

    monkeypatch.setattr(asyncio, "sleep", recording_sleep)
    start = clock.now()
    deadline = start + 0.010
    await clock.sleep_until(deadline)
    assert clock.now() >= deadline
    assert len(slept) == 1
    assert 0.0 < slept[0] <= deadline - 0.004 - start


async def test_between_ticks_runs_before_each_wait_with_the_deadline() -> None:
    seen: list[float] = []
    clock = RealClock(spin_s=0.0, between_ticks=seen.append)
    try:
        deadline = clock.now() + 0.002
        await clock.sleep_until(deadline)
        await clock.sleep_until(clock.now() - 1.0)  # a passed deadline: no slack, no call
        assert seen == [deadline]
    finally:
        clock.close()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.001])
def test_real_clock_rejects_a_bad_spin_window(bad: float) -> None:
    with pytest.raises(ValueError, match="spin_s"):
        RealClock(spin_s=bad)
