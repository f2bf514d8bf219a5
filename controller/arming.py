"""When the loop may arm the robot: only after it has run on time for a while.

A loop that has just started (imports still settling, the link and the view coming up, a busy
machine) can miss a run of deadlines before it is steady. Judging those ticks would latch a
fault before anyone asked the robot to move (issue 9, part 5). The loop therefore stays
``idle`` (drives powered, command zero, deadlines not judged) until ``on_time_ticks`` ticks
started within their period since the last deadline *streak* (as many late ticks in a row as
the supervisor would judge); a streak starts the count again, an isolated late tick of a busy
machine does not (requiring every tick on time, a loaded 2-core machine never armed). Once armed,
every tick's deadline is judged by the safety supervisor as the device asks (a fault on a real
robot, a recorded warning on the simulator).

Pure bookkeeping, no I/O: the loop calls ``note`` once per tick.
"""

from __future__ import annotations

from typing import Final

from controller import defaults

__all__ = ["DEFAULT_ARM_AFTER_TICKS", "ArmingGate"]

DEFAULT_ARM_AFTER_TICKS: Final = defaults.ARM_AFTER_TICKS
"""On-time ticks since the last deadline streak before the robot is armed (0.2 s at 500 Hz)."""


class ArmingGate:
    """Counts on-time ticks since the last deadline streak; ``ready`` at ``on_time_ticks``.

    Args:
        on_time_ticks: how many on-time ticks (since the last streak) arm the robot (≥ 1).

    Raises:
        ValueError: ``on_time_ticks`` below 1.
    """

    __slots__ = ("on_time_ticks", "streak")

    def __init__(self, on_time_ticks: int = DEFAULT_ARM_AFTER_TICKS) -> None:
        if on_time_ticks < 1:
            raise ValueError(f"on_time_ticks must be ≥ 1, got {on_time_ticks}")
        self.on_time_ticks = on_time_ticks
        self.streak = 0

    def note(self, on_time: bool, in_streak: bool = False) -> None:
        """One tick ran: on time (started within its period) or late; ``in_streak``: the late
        ticks in a row have reached the length the supervisor judges (the count restarts)."""
        if in_streak:
            self.streak = 0
        elif on_time:
            self.streak += 1

    @property
    def ready(self) -> bool:
        """The loop has run on time long enough to arm the robot."""
        return self.streak >= self.on_time_ticks
