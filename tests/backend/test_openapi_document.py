"""The OpenAPI document says what the server does: security schemes and each operation's
requirement, the page-size limit from settings, links from created objects to the operations
on them, 405 answers with the path's whole ``Allow`` set; it is served at ``/openapi.json`` as
well as under ``/api/v1/``, and ``/docs`` needs no host but this server."""

from __future__ import annotations

import re
from typing import Any

from fastapi.testclient import TestClient

from backend.api_docs import SWAGGER_FILES
from backend.openapi import LINKS, PUBLIC_OPERATIONS, SECURITY_SCHEMES
from backend.settings import Settings

HTTP_METHODS = ("get", "post", "put", "patch", "delete")


def _document(client: TestClient) -> dict[str, Any]:
    response = client.get("/api/v1/openapi.json")
    assert response.status_code == 200
    document: dict[str, Any] = response.json()
    return document


def test_the_document_is_served_at_both_urls(client: TestClient) -> None:
    assert client.get("/openapi.json").json() == _document(client)


def test_security_schemes_and_every_operations_requirement(client: TestClient) -> None:
    document = _document(client)
    assert document["components"]["securitySchemes"] == SECURITY_SCHEMES
    schemes = document["components"]["securitySchemes"]
    assert schemes["sessionCookie"] == {**schemes["sessionCookie"], "in": "cookie"}
    assert schemes["csrfHeader"]["name"] == "X-CSRF-Token"
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            security = operation["security"]
            if (method, path) in PUBLIC_OPERATIONS:
                assert security == []
            elif path.startswith("/api/v1/robot/"):
                assert security == [{"robotToken": []}]
            elif method == "get":
                assert security == [{"personalToken": []}, {"sessionCookie": []}]
            else:
                assert {"sessionCookie": [], "csrfHeader": []} in security, (method, path)
                assert {"personalToken": []} in security


def test_declared_security_matches_what_the_server_requires(client: TestClient) -> None:
    """Without credentials an operation that declares a requirement answers 401, a public
    one does not (schemathesis' ignored_auth check does the same on generated requests)."""
    for path, operations in _document(client)["paths"].items():
        concrete = re.sub(r"\{[^}]+\}", "1", path)
        for method, operation in operations.items():
            response = client.request(method.upper(), concrete, json={})
            if operation["security"]:
                assert response.status_code == 401, (method, path, response.status_code)
            else:
                assert response.status_code != 401 or path.endswith("/login"), (method, path)


def test_page_limits_come_from_settings(client: TestClient, settings: Settings) -> None:
    seen = 0
    for operations in _document(client)["paths"].values():
        for operation in operations.values():
            for parameter in operation.get("parameters", []):
                if parameter["name"] == "limit" and parameter["in"] == "query":
                    seen += 1
                    branches = parameter["schema"].get("anyOf", [parameter["schema"]])
                    integer = next(b for b in branches if b.get("type") == "integer")
                    assert integer["maximum"] == settings.page_size_max
                    assert integer["minimum"] == 1
    assert seen >= 5


def test_password_lengths_are_stated(client: TestClient) -> None:
    schemas = _document(client)["components"]["schemas"]
    create = schemas["UserCreate"]["properties"]["password"]["anyOf"][0]
    assert (create["minLength"], create["maxLength"]) == (12, 256)


def test_links_chain_create_read_update_delete(client: TestClient) -> None:
    document = _document(client)
    operation_ids = {
        operation["operationId"]
        for operations in document["paths"].values()
        for operation in operations.values()
    }
    users = document["paths"]["/api/v1/users"]["post"]["responses"]["201"]["links"]
    targets = {link["operationId"] for link in users.values()}
    assert {
        "read_user_api_v1_users__user_id__get",
        "delete_user_api_v1_users__user_id__delete",
    } <= (targets)
    for link in LINKS:
        method, path, status = link.source
        links = document["paths"][path][method]["responses"][status]["links"]
        for body in links.values():
            assert body["operationId"] in operation_ids
            _method, target_path = link.target
            for name in body["parameters"]:
                assert f"{{{name}}}" in target_path


def test_405_names_every_method_of_the_path(client: TestClient) -> None:
    for path, operations in _document(client)["paths"].items():
        concrete = re.sub(r"\{[^}]+\}", "1", path)
        documented = {method.upper() for method in operations}
        unused = next(m for m in HTTP_METHODS if m.upper() not in documented)
        response = client.request(unused.upper(), concrete)
        assert response.status_code == 405, (unused, path)
        allowed = {m.strip() for m in response.headers["allow"].split(",")}
        assert allowed - {"HEAD"} == documented, (path, allowed)
        assert "detail" in response.json()


def test_the_docs_page_loads_its_assets_from_this_server(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r"""(?:src|href)=["']([^"']+)["']""", page.text)
    assert urls, page.text
    for url in urls:
        assert url.startswith("/"), f"/docs refers to another host: {url}"
    assert "https://" not in page.text and "http://" not in page.text
    for name in SWAGGER_FILES:
        asset = client.get(f"/docs/assets/{name}")
        assert asset.status_code == 200 and len(asset.content) > 500, name
