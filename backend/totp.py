"""Time-based one-time passwords (RFC 6238, pyotp): the optional second factor of admins.

Codes have 6 digits and a 30-s step; a code of the step before or after the current one is
accepted too (clocks of phones drift), and each step's code works once: the step of the last
accepted code is stored on the user, and a code of that step or an earlier one is refused
(a replay of a code someone watched being typed). Time is an argument, so tests need no sleep.

Enrolment: :func:`new_secret` makes a secret, :func:`provisioning_uri` and :func:`qr_svg` show
it to the authenticator app; a first correct code confirms it (the user proves that the app
has it before sign-in starts asking for codes).

Storage: the secret is kept sealed (AES-GCM, ``backend.secret_box``) under a key derived from
the server's ``secret_key``, bound to the user's id: :func:`seal_secret`, :func:`open_secret`.
"""

from __future__ import annotations

import datetime as dt
import hmac
from typing import Final

import pyotp
import segno

from backend.secret_box import SecretKeys, open_sealed, seal
from backend.settings import Settings

ISSUER: Final = "HE-LRR Studio"
STEP_S: Final = 30
DIGITS: Final = 6
#: Steps before and after the current one whose codes are accepted.
DRIFT_STEPS: Final = 1
CODE_PATTERN: Final = r"^[0-9]{6}$"
#: The purpose the sealing key is derived for (also the column it protects).
KEY_PURPOSE: Final = "users.totp_secret"


def secret_keys(settings: Settings) -> SecretKeys:
    """The keys that seal and open TOTP secrets, from the server's secret key settings."""
    return SecretKeys.derive(
        settings.secret_key.get_secret_value(),
        purpose=KEY_PURPOSE,
        previous_secret_keys=[key.get_secret_value() for key in settings.previous_secret_keys],
    )


def _context(user_id: int) -> str:
    return f"{KEY_PURPOSE}:{user_id}"


def seal_secret(secret: str, *, user_id: int, keys: SecretKeys) -> str:
    """What ``users.totp_secret`` stores for ``secret`` of user ``user_id``."""
    return seal(secret, keys=keys, context=_context(user_id))


def open_secret(stored: str, *, user_id: int, keys: SecretKeys) -> tuple[str, bool]:
    """The secret in ``users.totp_secret`` of user ``user_id``, and whether it was sealed
    under a previous key (re-seal it). Raises ``SecretUnreadableError`` when no key opens it."""
    return open_sealed(stored, keys=keys, context=_context(user_id))


def new_secret() -> str:
    """A fresh random base32 secret (160 bits, as RFC 4226 recommends)."""
    return pyotp.random_base32(length=32)


def provisioning_uri(secret: str, *, username: str) -> str:
    """The ``otpauth://totp/…`` URI an authenticator app reads (from the QR code)."""
    return pyotp.TOTP(secret, digits=DIGITS, interval=STEP_S).provisioning_uri(
        name=username, issuer_name=ISSUER
    )


def qr_svg(uri: str) -> str:
    """The QR code of ``uri`` as an SVG ``data:`` URI (an <img> can show it; CSP allows data:)."""
    data_uri: str = segno.make(uri, error="m").svg_data_uri(scale=4, border=2)
    return data_uri


def code_at(secret: str, at: dt.datetime) -> str:
    """The code of ``secret`` for the step holding ``at`` (for tests and the CLI)."""
    return str(pyotp.TOTP(secret, digits=DIGITS, interval=STEP_S).at(at))


def matching_step(secret: str, code: str, *, now: dt.datetime, last_step: int | None) -> int | None:
    """The time step whose code ``code`` is, if it is one that may be used now, else None.

    Inputs: the base32 secret, the code typed, the current time (aware), and the step of the
    last code accepted for this user (None: none yet). A step at or before ``last_step`` is
    never accepted again.
    """
    if len(code) != DIGITS or not code.isdigit():
        return None
    totp = pyotp.TOTP(secret, digits=DIGITS, interval=STEP_S)
    current = int(now.timestamp()) // STEP_S
    for step in range(current - DRIFT_STEPS, current + DRIFT_STEPS + 1):
        if last_step is not None and step <= last_step:
            continue
        if hmac.compare_digest(str(totp.at(step * STEP_S)), code):
            return step
    return None
