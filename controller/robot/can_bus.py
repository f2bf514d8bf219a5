"""Opening the CAN bus a device file names: one place for every interface's quirks.

``helrr_shm`` is this project's shared-memory bus between processes of one machine
(``controller.robot.can_shm``), ``udp_multicast`` python-can's own without the echo of its own
frames (``controller.robot.can_udp``); neither has a bit rate. Every other name goes to
``can.Bus`` (``socketcan`` on a robot PC, ``virtual`` in unit tests, any python-can interface).
"""

from __future__ import annotations

from typing import Any

import can
from can.typechecking import CanFilters

from controller.robot.can_shm import SharedMemoryBus
from controller.robot.can_udp import open_udp_multicast

__all__ = ["UNTIMED_INTERFACES", "open_bus"]

UNTIMED_INTERFACES = frozenset({"helrr_shm", "udp_multicast"})
"""Interfaces with no bit timing: a device file's ``bitrate`` is not passed to them."""


def open_bus(
    interface: str,
    channel: str,
    bitrate: int,
    *,
    can_filters: CanFilters | None = None,
    **options: Any,
) -> can.BusABC:
    """The python-can bus ``interface``/``channel`` (errors as python-can raises them:
    ``can.CanError``, ``OSError``, ``ValueError``)."""
    if interface == "helrr_shm":
        return SharedMemoryBus(channel, can_filters=can_filters, **options)
    if interface == "udp_multicast":
        return open_udp_multicast(channel, can_filters=can_filters, **options)
    return can.Bus(interface=interface, channel=channel, bitrate=bitrate,
                   can_filters=can_filters, **options)  # fmt: skip
