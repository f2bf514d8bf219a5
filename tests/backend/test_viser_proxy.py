"""The authenticated proxy to a robot's viser view, against a real viser server on loopback."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
import viser
import zstandard
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.models import Robot
from controller.view.process import ClientUsers
from controller.view.scene import make_server
from tests.backend.conftest import UserClient
from tests.backend.link_support import linked_robot

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def view_server() -> Iterator[viser.ViserServer]:
    server = make_server(port=0, label="proxy test")
    yield server
    server.stop()


def viser_payload(frame: bytes) -> bytes:
    """The msgpack of a viser frame: 8 bytes raw size, 8 bytes compressed size, zstd data."""
    raw_size = int.from_bytes(frame[:8], "little")
    compressed_size = int.from_bytes(frame[8:16], "little")
    payload: bytes = zstandard.ZstdDecompressor().decompress(
        frame[16 : 16 + compressed_size], max_output_size=raw_size
    )
    return payload


def closed_with(user_client: TestClient, url: str, **kwargs: Any) -> WebSocketDisconnect:
    with (
        user_client.websocket_connect(url, **kwargs) as websocket,
        pytest.raises(WebSocketDisconnect) as closed,
    ):
        websocket.receive_bytes()
    return closed.value


def test_the_view_page_and_its_socket_come_through_the_proxy(
    client: TestClient,
    therapist_client: UserClient,
    robot: Robot,
    robot_token: str,
    view_server: viser.ViserServer,
) -> None:
    base = f"/robots/{robot.id}/view"
    with linked_robot(client, robot_token, view_port=view_server.get_port()):
        redirect = therapist_client.get(base, follow_redirects=False)
        assert redirect.status_code == 307
        assert redirect.headers["location"] == f"{base}/"
        page = therapist_client.get(f"{base}/")
        assert page.status_code == 200
        assert page.headers["content-type"].startswith("text/html")
        assert b"<html" in page.content.lower()
        assert therapist_client.get(f"{base}/no-such-file.js").status_code == 404
        assert therapist_client.get(f"{base}/../../etc/passwd").status_code == 404
        with therapist_client.websocket_connect(base, subprotocols=[SUBPROTOCOL]) as websocket:
            assert websocket.accepted_subprotocol == SUBPROTOCOL
            first = websocket.receive_bytes()
            assert len(first) > 0
            view_server.scene.add_frame("/proxy_marker", show_axes=False)
            for _ in range(20):
                if b"proxy_marker" in viser_payload(websocket.receive_bytes()):
                    break
            else:
                raise AssertionError("the scene change never came through the proxy")


def test_the_view_learns_the_signed_in_user_from_the_proxy(
    client: TestClient,
    therapist_client: UserClient,
    robot: Robot,
    robot_token: str,
    view_server: viser.ViserServer,
) -> None:
    """The proxy names the user on the upstream handshake; the view maps its client to them,
    so every GUI request it sends carries ``by`` (test_gui, test_runner take it from there)."""
    users = ClientUsers(view_server)
    base = f"/robots/{robot.id}/view"
    with (
        linked_robot(client, robot_token, view_port=view_server.get_port()),
        therapist_client.websocket_connect(base, subprotocols=[SUBPROTOCOL]) as websocket,
    ):
        websocket.receive_bytes()
        deadline = time.monotonic() + 10.0
        while not users.snapshot() and time.monotonic() < deadline:
            time.sleep(0.02)  # viser runs its callbacks on a thread of its own
        assert list(users.snapshot().values()) == [therapist_client.user.username]


def test_the_view_needs_a_clinical_sign_in(
    client: TestClient,
    researcher_client: UserClient,
    robot: Robot,
    robot_token: str,
    view_server: viser.ViserServer,
) -> None:
    base = f"/robots/{robot.id}/view"
    with linked_robot(client, robot_token, view_port=view_server.get_port()):
        assert client.get(f"{base}/").status_code == 401
        assert researcher_client.get(f"{base}/").status_code == 403
        anonymous = closed_with(client, base, subprotocols=[SUBPROTOCOL])
        assert anonymous.code == 1008
        assert "authentication required" in anonymous.reason
        researcher = closed_with(researcher_client, base, subprotocols=[SUBPROTOCOL])
        assert researcher.code == 1008
        assert "admin or therapist" in researcher.reason


def test_an_offline_robot_or_one_without_view_has_no_view(
    client: TestClient, therapist_client: UserClient, robot: Robot, robot_token: str
) -> None:
    base = f"/robots/{robot.id}/view"
    offline = therapist_client.get(f"{base}/")
    assert offline.status_code == 503
    assert "offline" in offline.json()["detail"]
    assert closed_with(therapist_client, base, subprotocols=[SUBPROTOCOL]).code == 1013
    with linked_robot(client, robot_token):
        response = therapist_client.get(f"{base}/")
        assert response.status_code == 503
        assert "runs no 3-D view" in response.json()["detail"]
    assert therapist_client.get("/robots/999999/view/").status_code == 503
