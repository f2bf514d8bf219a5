"""The view's one network rule: it binds to loopback only.

viser has no authentication, so browsers reach the view only through the backend's
authenticated proxy. The rule lives here, away from the view process and the scene, so that
both can import it without importing each other.
"""

from __future__ import annotations

import ipaddress

__all__ = ["check_loopback"]


def check_loopback(host: str) -> str:
    """Accept only a loopback bind address.

    Args:
        host: "localhost" or an IPv4/IPv6 literal.

    Returns:
        The host unchanged.

    Raises:
        ValueError: a host that is not loopback (viser has no authentication; browsers reach
            the view through the backend's authenticated proxy).
    """
    if host == "localhost":
        return host
    try:
        address = ipaddress.ip_address(host)
    except ValueError as exc:
        raise ValueError(f"host must be a loopback address, got {host!r}") from exc
    if not address.is_loopback:
        raise ValueError(
            f"host must be a loopback address (viser has no authentication), got {host!r}"
        )
    return host
