"""Schemathesis hooks for the live fuzz run (tests/backend/test_openapi_live.py), loaded by the
``st`` CLI through ``SCHEMATHESIS_HOOKS``.

The run authenticates with one admin's personal token, and a generated request may name that
token's id in ``DELETE /api/v1/auth/tokens/{token_id}``: revoking it would turn every later
request into a 401 and test nothing. Such a request is sent for an id that cannot exist
instead (still a real request, answered 404). The admin itself is safe without a hook: the
server refuses an admin's deactivating, demoting or deleting their own account (409).
"""

from __future__ import annotations

import os
from typing import Any, Final

import schemathesis

#: The id of the token the run authenticates with (set by the test).
TOKEN_ID_ENV: Final = "HELRR_FUZZ_TOKEN_ID"
UNUSED_ID: Final = 2**31 - 1
_REVOKE_PATH: Final = "/api/v1/auth/tokens/{token_id}"


@schemathesis.hook
def before_call(context: Any, case: Any, kwargs: dict[str, Any]) -> None:
    own = os.environ.get(TOKEN_ID_ENV)
    if own is None or case.method.upper() != "DELETE" or case.path != _REVOKE_PATH:
        return
    if str((case.path_parameters or {}).get("token_id")) == own:
        case.path_parameters["token_id"] = UNUSED_ID
