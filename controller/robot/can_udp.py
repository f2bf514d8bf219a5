"""python-can's ``udp_multicast`` bus without the echo of its own frames.

The simulated bus between processes (docs/hardware.md, "Timing") is python-can's
``udp_multicast`` interface: one UDP datagram per CAN frame to a multicast group on this host.
Multicast loopback hands every datagram to every member of the group, the sender included, and
python-can unpacks each one (msgpack, a checked ``Message``) before anyone can look at it: on
this machine 50–70 µs per frame, so the controller paid for its own SYNC and RPDOs and the drive
simulator for its own seven TPDOs every period, a quarter of the receive work. A CAN controller
does not hand its own frames back either (SocketCAN only on request).

``EchoFreeUdpMulticastBus`` sends from a socket of its own (connected to the group, so its
address is known) and drops datagrams from that address before unpacking them. The wire format
is python-can's, so any other ``udp_multicast`` member (a ``can.logger``, a sniffer) still sees
every frame, and these buses see theirs.
"""

from __future__ import annotations

import socket
import struct
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from can.typechecking import CanFilters

__all__ = ["EchoFreeUdpMulticastBus", "open_udp_multicast"]


class EchoFreeUdpMulticastBus(UdpMulticastBus):
    """A ``udp_multicast`` bus that never receives the frames it sent (module docstring)."""

    def __init__(
        self,
        channel: str = UdpMulticastBus.DEFAULT_GROUP_IPv6,
        port: int = 43113,
        hop_limit: int = 1,
        **kwargs: Any,
    ) -> None:
        super().__init__(channel, port, hop_limit, **kwargs)
        destination = self._multicast._send_destination
        ipv6 = len(destination) == 4
        sender = socket.socket(socket.AF_INET6 if ipv6 else socket.AF_INET, socket.SOCK_DGRAM)
        if ipv6:
            sender.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hop_limit)
        else:
            sender.setsockopt(
                socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("b", hop_limit)
            )
        sender.connect(destination)
        self._sender = sender
        self.own_address: tuple[str, int] = sender.getsockname()[:2]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and self.protocol is not can.CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        try:
            self._sender.settimeout(timeout)
            self._sender.send(pack_message(msg))
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as error:
            raise can.CanOperationError("failed to send via socket") from error

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            result = self._multicast.recv(timeout)
            if not result:
                return None, False
            data, sender, timestamp = result
            if tuple(sender[:2]) != self.own_address:
                break
            # Our own frame: look once more without waiting; BusABC.recv keeps waiting for
            # what is left of a blocking timeout.
            timeout = 0.0
        try:
            message = unpack_message(data, replace={"timestamp": timestamp}, check=True)
        except Exception as exc:
            raise can.CanOperationError("could not unpack received message") from exc
        if message.is_fd and self.protocol is not can.CanProtocol.CAN_FD:
            return None, False
        return message, False

    def shutdown(self) -> None:
        self._sender.close()
        super().shutdown()


def open_udp_multicast(
    channel: str, *, can_filters: CanFilters | None = None, **options: Any
) -> EchoFreeUdpMulticastBus:
    """The bus for a device file's ``interface = "udp_multicast"``, ``channel`` the group."""
    return EchoFreeUdpMulticastBus(channel, can_filters=can_filters, **options)
