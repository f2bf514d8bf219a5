"""The real-time set-up: what is asked for, and how each refusal falls back (no timing here)."""

from __future__ import annotations

import gc
import logging
import os
from collections.abc import Iterator

import pytest

from controller import clock as clock_module
from controller import realtime
from controller.realtime import MCL_CURRENT, MCL_FUTURE, TickGc, prepare_realtime


@pytest.fixture(autouse=True)
def _fresh_warnings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(realtime, "_warned", set())
    monkeypatch.setattr(clock_module, "_realtime_warned", False)


@pytest.fixture
def collector() -> Iterator[None]:
    """Leave the process's collector as it was (enabled, same thresholds, nothing frozen)."""
    thresholds = gc.get_threshold()
    enabled = gc.isenabled()
    yield
    gc.set_threshold(*thresholds)
    gc.unfreeze()
    if enabled:
        gc.enable()


def test_mlockall_asks_for_current_and_future_pages(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: calls.append(flags) or 0)
    assert realtime.lock_memory() is True
    assert calls == [MCL_CURRENT | MCL_FUTURE]


def test_mlockall_refused_warns_once_and_goes_on(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: 12)  # ENOMEM: over ulimit -l
    with caplog.at_level(logging.WARNING, logger="controller.realtime"):
        assert realtime.lock_memory() is False
        assert realtime.lock_memory() is False
    assert caplog.text.count("mlockall refused") == 1


def test_pin_to_cpu_refuses_a_cpu_outside_the_affinity(monkeypatch: pytest.MonkeyPatch) -> None:
    pinned: list[set[int]] = []
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: pinned.append(set(cpus)))
    allowed = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match="--cpu"):
        realtime.pin_to_cpu(max(allowed) + 1)
    assert pinned == []
    realtime.pin_to_cpu(allowed[0])
    assert pinned == [{allowed[0]}]


def test_pin_to_cpu_names_the_option_when_the_cgroup_refuses_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def refuse(pid: int, cpus: object) -> None:
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    with pytest.raises(ValueError, match=r"--cpu .* got 0"):
        realtime.pin_to_cpu(0)


def test_keep_off_cpu_leaves_the_loops_cpu_to_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    masks: list[set[int]] = []
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: masks.append(set(cpus)))
    assert realtime.keep_off_cpu(2) == frozenset({0, 1, 3})
    assert masks == [{0, 1, 3}]
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {2})
    assert realtime.keep_off_cpu(2) is None  # the only CPU: nothing to keep off
    assert masks == [{0, 1, 3}]


@pytest.mark.usefixtures("collector")
def test_prepare_realtime_falls_back_on_every_refusal(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(pid: int, policy: int, param: os.sched_param) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: 1)  # EPERM
    tick_gc = TickGc()
    with caplog.at_level(logging.WARNING):
        report = prepare_realtime(tick_gc=tick_gc)
    assert (report.fifo, report.memory_locked, report.cpu, report.gc_frozen) == (
        False, False, None, True,
    )  # fmt: skip
    assert "SCHED_FIFO" in caplog.text and "mlockall refused" in caplog.text
    # The collector is taken over even without the privileges (it needs none).
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    tick_gc.stop()
    assert gc.isenabled()


def test_prepare_realtime_asks_for_nothing_when_told(monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*args: object) -> int:
        raise AssertionError("not asked for")

    monkeypatch.setattr(os, "sched_setscheduler", forbidden)
    monkeypatch.setattr(realtime, "_mlockall", forbidden)
    report = prepare_realtime(fifo=False, lock=False)
    assert (report.fifo, report.memory_locked, report.gc_frozen) == (False, False, False)


class FakeTime:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


@pytest.mark.usefixtures("collector")
def test_tick_gc_collects_only_with_slack_and_forces_the_young_generation_at_the_bound() -> None:
    now = FakeTime()
    tick_gc = TickGc(min_slack_s=0.001, force_factor=3, now=now)
    tick_gc.start()
    gc.set_threshold(10, 10, 10)
    assert tick_gc.due() == -1
    junk = [[] for _ in range(15)]  # tracked containers past the young threshold
    assert tick_gc.due() == 0
    tick_gc(now.now_s + 0.0005)  # too little slack: put off
    assert tick_gc.stats.deferred == 1 and tick_gc.stats.collections == [0, 0, 0]
    tick_gc(now.now_s + 0.002)  # slack: collected
    assert tick_gc.stats.collections == [1, 0, 0]
    assert tick_gc.due() == -1
    junk += [[] for _ in range(40)]  # past force_factor × threshold
    tick_gc(now.now_s + 0.0001)
    assert tick_gc.stats.forced == 1 and tick_gc.stats.collections == [2, 0, 0]
    del junk
    tick_gc.stop()
    tick_gc(now.now_s + 1.0)  # stopped: does nothing
    assert tick_gc.stats.collections == [2, 0, 0]


@pytest.mark.usefixtures("collector")
def test_tick_gc_runs_the_generation_cpython_would() -> None:
    now = FakeTime()
    tick_gc = TickGc(min_slack_s=0.0, now=now)
    tick_gc.start()
    gc.set_threshold(5, 2, 2)
    collected: list[int] = []
    keep = []
    for _ in range(13):
        keep.extend([] for _ in range(8))
        generation = tick_gc.due()
        tick_gc(now.now_s + 1.0)
        collected.append(generation)
    tick_gc.stop()
    # CPython's rule: a generation is collected once its count passed its threshold (2), so
    # every fourth collection is a middle one, and the fourth middle one is a full one.
    assert collected == [0, 0, 0, 1] * 3 + [2]
    assert tick_gc.stats.collections == [9, 3, 1]


def test_tick_gc_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="min_slack_s"):
        TickGc(min_slack_s=-1.0)
    with pytest.raises(ValueError, match="force_factor"):
        TickGc(force_factor=0)
