"""The sealing of secrets the server reads back (``backend.secret_box``): round trips, binding
to the row, key rotation, and refusal of anything altered or sealed under an unknown key."""

from __future__ import annotations

import pytest

from backend.secret_box import (
    FORMAT_PREFIX,
    SecretKeys,
    SecretUnreadableError,
    derive_key,
    open_sealed,
    seal,
    sealed_length,
)

OLD = "old secret key text, long enough to be a real one"
NEW = "new secret key text, equally long and random-looking"


def test_a_sealed_secret_opens_only_for_its_context_and_hides_the_plaintext() -> None:
    keys = SecretKeys.derive(NEW, purpose="users.totp_secret")
    sealed = seal("JBSWY3DPEHPK3PXPJBSWY3DPEHPK3PXP", keys=keys, context="users.totp_secret:7")
    assert sealed.startswith(FORMAT_PREFIX)
    assert "JBSWY3DP" not in sealed
    assert len(sealed) == sealed_length(32) <= 128  # fits users.totp_secret
    assert open_sealed(sealed, keys=keys, context="users.totp_secret:7") == (
        "JBSWY3DPEHPK3PXPJBSWY3DPEHPK3PXP",
        False,
    )
    assert seal("same", keys=keys, context="c") != seal("same", keys=keys, context="c")
    with pytest.raises(SecretUnreadableError):
        open_sealed(sealed, keys=keys, context="users.totp_secret:8")  # another user's row


def test_purposes_get_unrelated_keys() -> None:
    assert derive_key(NEW, purpose="a") != derive_key(NEW, purpose="b")
    assert derive_key(NEW, purpose="a") == derive_key(NEW, purpose="a")
    assert len(derive_key(NEW, purpose="a")) == 32


def test_a_previous_key_still_opens_and_says_the_value_needs_resealing() -> None:
    old = SecretKeys.derive(OLD, purpose="p")
    rotated = SecretKeys.derive(NEW, purpose="p", previous_secret_keys=[OLD])
    sealed = seal("secret", keys=old, context="c")
    assert open_sealed(sealed, keys=rotated, context="c") == ("secret", True)
    assert open_sealed(seal("secret", keys=rotated, context="c"), keys=rotated, context="c") == (
        "secret",
        False,
    )
    with pytest.raises(SecretUnreadableError, match="secret key"):
        open_sealed(sealed, keys=SecretKeys.derive(NEW, purpose="p"), context="c")


@pytest.mark.parametrize("stored", ["JBSWY3DPEHPK3PXP", "v1:!!!", "v1:", "v1:QUJD"])
def test_what_is_not_a_sealed_value_is_refused(stored: str) -> None:
    with pytest.raises(SecretUnreadableError):
        open_sealed(stored, keys=SecretKeys.derive(NEW, purpose="p"), context="c")


def test_an_altered_sealed_value_is_refused() -> None:
    keys = SecretKeys.derive(NEW, purpose="p")
    sealed = seal("secret", keys=keys, context="c")
    body = sealed[len(FORMAT_PREFIX) :]
    flipped = body[:10] + ("A" if body[10] != "A" else "B") + body[11:]
    with pytest.raises(SecretUnreadableError):
        open_sealed(FORMAT_PREFIX + flipped, keys=keys, context="c")
