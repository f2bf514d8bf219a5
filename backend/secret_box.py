"""Secrets the server must read back (TOTP keys) encrypted at rest with its own secret key.

A password can be stored as a hash; a TOTP secret cannot, because checking a code needs the
secret itself. So it is sealed with AES-256-GCM under a key derived (HKDF-SHA256) from the
server's ``secret_key`` for this one purpose: a copy of the database or a backup without the
key does not reveal the secrets. The sealed text names its format (``v1:``) and binds the row
it belongs to (``context``, e.g. ``users.totp_secret:42``) as associated data, so a sealed value
copied onto another user's row does not open.

Rotation: :class:`SecretKeys` holds the current key and any previous ones. Opening tries each;
:func:`open_sealed` says when a value was sealed under a previous key, so the caller re-seals
it under the current one. Pure functions, no I/O.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

FORMAT_PREFIX: Final = "v1:"
NONCE_BYTES: Final = 12
KEY_BYTES: Final = 32
_HKDF_SALT: Final = b"helrr-studio secret box"


class SecretUnreadableError(Exception):
    """A sealed value opens under none of the keys (the secret key changed, or it was altered)."""


def derive_key(secret_key: str, *, purpose: str) -> bytes:
    """The 256-bit AES key for ``purpose`` (e.g. ``"users.totp_secret"``) from the server's
    secret key text; a different purpose gives an unrelated key."""
    hkdf = HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=_HKDF_SALT,
                info=purpose.encode())  # fmt: skip
    return hkdf.derive(secret_key.encode())


@dataclass(frozen=True)
class SecretKeys:
    """The keys of one purpose: ``current`` seals, ``current`` then ``previous`` open."""

    current: bytes
    previous: tuple[bytes, ...] = ()

    @classmethod
    def derive(
        cls, secret_key: str, *, purpose: str, previous_secret_keys: Sequence[str] = ()
    ) -> SecretKeys:
        """Keys of ``purpose`` from the current secret key text and any previous ones."""
        return cls(
            current=derive_key(secret_key, purpose=purpose),
            previous=tuple(derive_key(key, purpose=purpose) for key in previous_secret_keys),
        )


def seal(plaintext: str, *, keys: SecretKeys, context: str) -> str:
    """``plaintext`` encrypted under the current key, as ``v1:`` + URL-safe base64 of nonce,
    ciphertext and tag (12 + len + 16 bytes). ``context`` must be given again to open it."""
    nonce = os.urandom(NONCE_BYTES)
    sealed = AESGCM(keys.current).encrypt(nonce, plaintext.encode(), context.encode())
    return FORMAT_PREFIX + base64.urlsafe_b64encode(nonce + sealed).decode("ascii")


def sealed_length(plaintext_chars: int) -> int:
    """The length of :func:`seal`'s text for an ASCII plaintext of ``plaintext_chars``."""
    raw = NONCE_BYTES + plaintext_chars + 16
    return len(FORMAT_PREFIX) + 4 * ((raw + 2) // 3)


def open_sealed(sealed: str, *, keys: SecretKeys, context: str) -> tuple[str, bool]:
    """The plaintext of a :func:`seal` text, and whether it was sealed under a previous key
    (the caller should re-seal it under the current one).

    Raises:
        SecretUnreadableError: not a sealed text, or no key opens it for ``context``.
    """
    if not sealed.startswith(FORMAT_PREFIX):
        raise SecretUnreadableError("not a sealed value")
    try:
        raw = base64.urlsafe_b64decode(sealed[len(FORMAT_PREFIX) :].encode("ascii"))
    except ValueError as exc:
        raise SecretUnreadableError("not a sealed value") from exc
    nonce, body = raw[:NONCE_BYTES], raw[NONCE_BYTES:]
    for index, key in enumerate((keys.current, *keys.previous)):
        try:
            plaintext = AESGCM(key).decrypt(nonce, body, context.encode())
        except (InvalidTag, ValueError):
            continue
        return plaintext.decode(), index > 0
    raise SecretUnreadableError("no key opens it: was the server's secret key changed?")
