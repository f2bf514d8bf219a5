"""Progressive sign-in delays per account and per client address (in memory, no I/O).

A hard lock after N failures lets anyone lock out every account, the only admin's included.
Instead, failures make the next attempt wait, longer with every failure (doubling from
``base_delay_s`` up to ``max_delay_s``), and an attempt that arrives too early is refused
without checking its password, and without counting:

- **Per address**: every failure of an address (any account) counts; after
  ``address.free_failures`` it waits before any further attempt.
- **Per account**: every failure on an account (any address) counts, and after
  ``account.free_failures`` *each address that failed on it* waits the account's delay after
  its own last failure before trying that account again. An address that has not failed on
  the account is not held back by it, so the owner signing in from their own, unthrottled
  address passes with the right password at once — and after their own typo, after the delay
  they were told (``Retry-After``), which later failures elsewhere cannot extend. The price:
  an attacker spread over many addresses gains one guess per address per delay, which the
  per-address count then slows too.

Failures older than ``window_s`` are forgotten. With several worker processes each keeps its
own counts. Time is passed in (``now_s``, seconds on any monotonic-enough clock).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Final, Literal

#: Entries kept before stale ones are pruned (bounds memory under a flood of random names).
_PRUNE_AT: Final = 10_000


@dataclass(frozen=True, slots=True)
class DelayPolicy:
    """How failures turn into a wait: none for the first ``free_failures``, then
    ``base_delay_s``, doubling with each further failure, at most ``max_delay_s``."""

    free_failures: int
    base_delay_s: float
    max_delay_s: float

    def delay_s(self, failures: int) -> float:
        """The wait after ``failures`` failures within the window, s."""
        extra = failures - self.free_failures
        if extra <= 0:
            return 0.0
        return min(self.max_delay_s, self.base_delay_s * 2.0 ** min(extra - 1, 60))


@dataclass(frozen=True, slots=True)
class Wait:
    """An attempt must wait ``seconds`` because of its ``scope`` (the address or the account)."""

    scope: Literal["address", "account"]
    seconds: float


@dataclass
class _Count:
    times_s: deque[float] = field(default_factory=deque)
    until_s: float = 0.0

    def forget_before(self, cutoff_s: float) -> None:
        while self.times_s and self.times_s[0] <= cutoff_s:
            self.times_s.popleft()


class LoginThrottle:
    """Failure counts and delays keyed by account (``user:<name>``) and address; thread-safe."""

    def __init__(self, *, window_s: float, account: DelayPolicy, address: DelayPolicy) -> None:
        self.window_s = window_s
        self.account = account
        self.address = address
        self._accounts: dict[str, _Count] = {}
        self._addresses: dict[str, _Count] = {}
        # (account, address) → when that address may try that account again, s.
        self._pairs: dict[tuple[str, str], float] = {}
        self._lock = threading.Lock()

    def wait(self, *, account: str, address: str, now_s: float) -> Wait | None:
        """Why an attempt on ``account`` from ``address`` must wait now, or None."""
        with self._lock:
            entry = self._addresses.get(address)
            if entry is not None and entry.until_s > now_s:
                return Wait("address", entry.until_s - now_s)
            until_s = self._pairs.get((account, address), 0.0)
            if until_s > now_s:
                return Wait("account", until_s - now_s)
            return None

    def fail(self, *, account: str, address: str, now_s: float) -> tuple[Wait | None, int]:
        """Count a failed attempt; returns the wait it now imposes on this address (the
        longer of the two scopes, None when none) and the account's failures in the window."""
        with self._lock:
            cutoff_s = now_s - self.window_s
            by_address = self._addresses.setdefault(address, _Count())
            by_address.forget_before(cutoff_s)
            by_address.times_s.append(now_s)
            by_address.until_s = now_s + self.address.delay_s(len(by_address.times_s))
            by_account = self._accounts.setdefault(account, _Count())
            by_account.forget_before(cutoff_s)
            by_account.times_s.append(now_s)
            account_delay_s = self.account.delay_s(len(by_account.times_s))
            by_account.until_s = now_s + account_delay_s
            self._pairs[(account, address)] = now_s + account_delay_s
            self._prune(now_s)
            address_wait_s = by_address.until_s - now_s
            wait = None
            if address_wait_s > 0 or account_delay_s > 0:
                wait = (
                    Wait("address", address_wait_s)
                    if address_wait_s > account_delay_s
                    else Wait("account", account_delay_s)
                )
            return wait, len(by_account.times_s)

    def failures(self, account: str, now_s: float) -> int:
        """The account's failures within the window."""
        with self._lock:
            entry = self._accounts.get(account)
            if entry is None:
                return 0
            entry.forget_before(now_s - self.window_s)
            return len(entry.times_s)

    def succeed(self, *, account: str, address: str) -> None:
        """After a successful sign-in: forget the account's failures and delays. The
        address's own count stays (knowing one password does not excuse guessing others)."""
        with self._lock:
            self._forget_account(account)

    def unlock(self, account: str) -> None:
        """An admin's unlock: forget the account's failures and every address's delay on it."""
        with self._lock:
            self._forget_account(account)

    def _forget_account(self, account: str) -> None:
        self._accounts.pop(account, None)
        for pair in [pair for pair in self._pairs if pair[0] == account]:
            del self._pairs[pair]

    def _prune(self, now_s: float) -> None:
        if len(self._accounts) + len(self._addresses) + len(self._pairs) < _PRUNE_AT:
            return
        cutoff_s = now_s - self.window_s
        for table in (self._accounts, self._addresses):
            stale = [
                key
                for key, entry in table.items()
                if entry.until_s <= now_s and (not entry.times_s or entry.times_s[-1] <= cutoff_s)
            ]
            for key in stale:
                del table[key]
        for pair in [pair for pair, until_s in self._pairs.items() if until_s <= now_s]:
            del self._pairs[pair]
