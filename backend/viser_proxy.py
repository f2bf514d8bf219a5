"""The authenticated reverse proxy to each robot's viser 3-D view: ``/robots/{id}/view/…``.

viser has no authentication, so the controller's view binds 127.0.0.1 (DESIGN.md §1) and
reports its port in the link's ``hello``; browsers reach it only through here, signed in as an
admin or therapist (the view's GUI panel pauses, stops and tunes the robot, so it is a control
surface like the session page). The browser's cookies and credentials are never forwarded;
the upstream handshake carries the signed-in user's name instead (``X-Helrr-User``), and the
view attributes every GUI request to that user: a parameter change made in the view is stored
as made by them (``parameter_changes.changed_by_id``, audited with ``changed_by``).

- ``GET /robots/{id}/view`` redirects to ``/robots/{id}/view/``: the viser page derives its
  socket URL from the page URL minus a trailing slash, so it connects to ``…/view``.
- ``GET /robots/{id}/view/{path}`` forwards to ``http://127.0.0.1:<port>/{path}`` and streams
  the answer back as it is (compressed bytes stay compressed).
- ``WebSocket /robots/{id}/view`` (also ``…/view/``) connects to ``ws://127.0.0.1:<port>/`` with
  the subprotocols the page asked for (``viser-v<version>``), accepts the browser with the one
  viser selected, and copies frames both ways until either side closes.

A robot that is offline or runs no view answers 503 (HTTP) or closes with 1013 (socket); a
handshake without a clinical sign-in closes with 1008 and the reason.

The view must run on the backend's host (``helrr up``, one machine); a controller on another
machine keeps its view to itself.
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import suppress
from typing import Any, Final

import httpx
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import RedirectResponse, Response, StreamingResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, WebSocketException
from websockets.typing import Subprotocol

from backend.api.deps import MAX_ID, ClinicalUser, IdPath, get_principal
from backend.errors import ApiError, Forbidden, NotFound
from backend.link.hub import LinkHub, LinkHubDep, get_hub
from controller.view.snapshot import VIEW_USER_HEADER

logger = logging.getLogger(__name__)

router = APIRouter(include_in_schema=False)

VIEW_HOST: Final = "127.0.0.1"
MAX_FRAME_BYTES: Final = 50 * 1024 * 1024
"""viser's own frame limit (scene uploads can be large)."""
UPSTREAM_TIMEOUT_S: Final = 10.0
CLOSE_POLICY: Final = 1008
CLOSE_TRY_AGAIN: Final = 1013
_FORWARD_REQUEST_HEADERS: Final = (
    "accept",
    "accept-encoding",
    "accept-language",
    "if-none-match",
    "if-modified-since",
    "range",
    "user-agent",
)
_FORWARD_RESPONSE_HEADERS: Final = (
    "content-type",
    "content-encoding",
    "content-length",
    "cache-control",
    "etag",
    "last-modified",
    "content-range",
    "accept-ranges",
)


class ViewUnavailable(ApiError):  # noqa: N818 - reads as the condition
    """The robot has no reachable view right now (HTTP 503)."""

    status_code = 503


def view_port(hub: LinkHub, robot_id: int) -> int:
    """The port of the robot's view on 127.0.0.1.

    Raises:
        ViewUnavailable: the robot is offline or runs no view.
    """
    presence = hub.presence(robot_id)
    if presence is None or not presence.online:
        raise ViewUnavailable(f"robot {robot_id} is offline: its 3-D view is not available")
    if presence.view_port is None:
        raise ViewUnavailable(f"robot {robot_id} runs no 3-D view (its controller has none)")
    return presence.view_port


def _clean_path(path: str) -> str:
    segments = [segment for segment in path.split("/") if segment and segment != "."]
    if any(segment == ".." for segment in segments):
        raise NotFound("no such file")
    return "/".join(segments)


@router.get("/robots/{robot_id}/view")
def view_root(robot_id: IdPath, user: ClinicalUser) -> RedirectResponse:
    """The view's page lives under the trailing slash."""
    return RedirectResponse(f"/robots/{robot_id}/view/", status_code=307)


@router.get("/robots/{robot_id}/view/{path:path}")
async def view_asset(
    robot_id: IdPath, path: str, request: Request, user: ClinicalUser, hub: LinkHubDep
) -> Response:
    """Forward a GET to the robot's viser server and stream its answer back."""
    port = view_port(hub, robot_id)
    url = httpx.URL(f"http://{VIEW_HOST}:{port}/{_clean_path(path)}")
    if request.url.query:
        url = url.copy_with(query=request.url.query.encode("ascii", "replace"))
    headers = {
        name: value
        for name, value in request.headers.items()
        if name.lower() in _FORWARD_REQUEST_HEADERS
    }
    client = httpx.AsyncClient(timeout=UPSTREAM_TIMEOUT_S)
    try:
        upstream = await client.send(client.build_request("GET", url, headers=headers), stream=True)
    except httpx.HTTPError as exc:
        await client.aclose()
        raise ViewUnavailable(f"robot {robot_id}'s 3-D view does not answer ({exc})") from exc

    async def close() -> None:
        await upstream.aclose()
        await client.aclose()

    return StreamingResponse(
        upstream.aiter_raw(),
        status_code=upstream.status_code,
        headers={
            name: value
            for name, value in upstream.headers.items()
            if name.lower() in _FORWARD_RESPONSE_HEADERS
        },
        background=BackgroundTask(close),
    )


def _check_clinical(websocket: WebSocket) -> str:
    """The signed-in clinician's username; the view attributes its GUI requests to them."""
    factory: sessionmaker[Session] = websocket.app.state.session_factory
    with factory() as db:
        principal = get_principal(
            websocket, db, websocket.app.state.settings, websocket.app.state.clock
        )
    if principal.user.role not in ("admin", "therapist"):
        raise Forbidden(f"the 3-D view needs the role admin or therapist; you are "
                        f"{principal.user.role}")  # fmt: skip
    return principal.user.username


async def _browser_to_view(websocket: WebSocket, upstream: ClientConnection) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        data: Any = message.get("bytes")
        if data is None:
            data = message.get("text")
        if data is not None:
            await upstream.send(data)


async def _view_to_browser(websocket: WebSocket, upstream: ClientConnection) -> None:
    async for data in upstream:
        if isinstance(data, bytes):
            await websocket.send_bytes(data)
        else:
            await websocket.send_text(data)


async def _refuse(websocket: WebSocket, subprotocols: list[str], code: int, reason: str) -> None:
    logger.info("view socket refused: %s", reason)
    await websocket.accept(subprotocol=subprotocols[0] if subprotocols else None)
    await websocket.close(code=code, reason=reason[:120])


async def view_socket(websocket: WebSocket, robot_id: str) -> None:
    """Relay the view page's WebSocket to the robot's viser server."""
    subprotocols = [str(item) for item in websocket.scope.get("subprotocols", [])]
    if not robot_id.isdigit() or not 1 <= int(robot_id) <= MAX_ID:
        await _refuse(websocket, subprotocols, CLOSE_POLICY, f"no robot {robot_id[:20]!r}")
        return
    try:
        username = await run_in_threadpool(_check_clinical, websocket)
        port = view_port(get_hub(websocket), int(robot_id))
    except ViewUnavailable as exc:
        await _refuse(websocket, subprotocols, CLOSE_TRY_AGAIN, exc.detail)
        return
    except ApiError as exc:
        await _refuse(websocket, subprotocols, CLOSE_POLICY, exc.detail)
        return
    try:
        upstream = await connect(
            f"ws://{VIEW_HOST}:{port}/",
            subprotocols=[Subprotocol(item) for item in subprotocols] or None,
            additional_headers={VIEW_USER_HEADER: username},
            max_size=MAX_FRAME_BYTES,
            compression=None,
            open_timeout=UPSTREAM_TIMEOUT_S,
        )
    except (OSError, WebSocketException, TimeoutError) as exc:
        await _refuse(websocket, subprotocols, CLOSE_TRY_AGAIN,
                      f"robot {robot_id}'s 3-D view does not answer ({exc})")  # fmt: skip
        return
    try:
        await websocket.accept(subprotocol=upstream.subprotocol)
        tasks = [
            asyncio.create_task(_browser_to_view(websocket, upstream)),
            asyncio.create_task(_view_to_browser(websocket, upstream)),
        ]
        _done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in tasks:
            with suppress(asyncio.CancelledError, ConnectionClosed, WebSocketDisconnect,
                          RuntimeError, OSError):  # fmt: skip
                await task
    finally:
        await upstream.close()
        if websocket.client_state == WebSocketState.CONNECTED:
            with suppress(RuntimeError, OSError):
                await websocket.close()


router.add_api_websocket_route("/robots/{robot_id}/view", view_socket)
router.add_api_websocket_route("/robots/{robot_id}/view/", view_socket)
