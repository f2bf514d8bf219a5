"""The shared-memory SPSC ring: a model check of wraparound and fullness, and a producer in
another process whose messages must arrive whole and in order (no torn reads)."""

from __future__ import annotations

import multiprocessing
import time
import zlib
from collections import deque

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.ring import RingError, SharedCounters, SpscRing

_OPS = st.lists(
    st.one_of(
        st.integers(min_value=0, max_value=60).map(lambda n: ("push", n)), st.just(("pop", 0))
    ),
    max_size=200,
)


@settings(max_examples=150, deadline=None)
@given(capacity=st.integers(min_value=16, max_value=96), ops=_OPS)
def test_the_ring_behaves_as_a_bounded_fifo_of_byte_counts(
    capacity: int, ops: list[tuple[str, int]]
) -> None:
    ring = SpscRing.create(capacity)
    try:
        model: deque[bytes] = deque()
        used = 0
        refused = 0
        serial = 0
        for op, n in ops:
            if op == "push":
                message = bytes((serial + i) % 256 for i in range(n))
                serial += 1
                if 4 + n > capacity:
                    with pytest.raises(RingError):
                        ring.push(message)
                    continue
                fits = used + 4 + n <= capacity
                assert ring.push(message) is fits
                if fits:
                    model.append(message)
                    used += 4 + n
                else:
                    refused += 1
            else:
                expected = model.popleft() if model else None
                assert ring.pop() == expected
                if expected is not None:
                    used -= 4 + len(expected)
            assert ring.used_bytes == used
            assert ring.full_count == refused
        assert ring.drain() == list(model)
        assert ring.pop() is None
    finally:
        ring.close()


def test_a_message_that_can_never_fit_is_an_error_and_a_full_ring_is_counted() -> None:
    ring = SpscRing.create(32)
    try:
        with pytest.raises(RingError, match="never fit"):
            ring.push(b"x" * 29)
        assert ring.push(b"a" * 20)
        assert not ring.push(b"b" * 20)
        assert ring.full_count == 1
        assert ring.pop() == b"a" * 20
        assert ring.push(b"b" * 20)  # wraps over the end
        assert ring.pop() == b"b" * 20
    finally:
        ring.close()


def test_drain_until_stops_at_the_counter_it_was_given() -> None:
    ring = SpscRing.create(256)
    try:
        ring.push(b"1")
        ring.push(b"2")
        mark = ring.head_now()
        ring.push(b"3")
        assert ring.drain_until(mark) == [b"1", b"2"]
        assert ring.drain() == [b"3"]
    finally:
        ring.close()


def test_attaching_to_a_missing_ring_names_it() -> None:
    with pytest.raises(RingError, match="no ring named"):
        SpscRing.attach("helrr-no-such-ring")


def _produce(name: str, count: int) -> None:
    ring = SpscRing.attach(name)
    try:
        for seq in range(count):
            body = seq.to_bytes(4, "little") * (1 + seq % 23)
            message = body + zlib.crc32(body).to_bytes(4, "little")
            while not ring.push(message):
                time.sleep(0)  # the test's producer may wait; the loop never does
    finally:
        ring.close()


def test_messages_from_another_process_arrive_whole_and_in_order() -> None:
    count = 3000
    ring = SpscRing.create(200)  # small: the producer keeps wrapping and finding it full
    producer = multiprocessing.get_context("spawn").Process(
        target=_produce, args=(ring.name, count), daemon=True
    )
    producer.start()
    try:
        seq = 0
        deadline = time.monotonic() + 60.0
        while seq < count:
            assert time.monotonic() < deadline, f"only {seq} of {count} messages arrived"
            message = ring.pop()
            if message is None:
                continue
            body, crc = message[:-4], message[-4:]
            assert zlib.crc32(body).to_bytes(4, "little") == crc, f"torn message {seq}"
            assert body == seq.to_bytes(4, "little") * (1 + seq % 23)
            seq += 1
        producer.join(10.0)
        assert producer.exitcode == 0
        assert ring.full_count > 0  # the ring was full at times, and that was counted
    finally:
        if producer.is_alive():
            producer.kill()
        ring.close()


def test_shared_counters_are_seen_by_the_other_side() -> None:
    counters = SharedCounters.create(4)
    other = SharedCounters.attach(counters.name)
    try:
        counters.words[2] = 7
        assert other.words[2] == 7
        other.words[3] += 1
        assert counters.words[3] == 1
    finally:
        other.close()
        counters.close()
