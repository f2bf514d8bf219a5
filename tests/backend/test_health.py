"""``GET /api/v1/health`` reports the backend's own free space (issue 9, part 4)."""

from __future__ import annotations

import os
from pathlib import Path

from fastapi.testclient import TestClient

from backend.api.routes.health import disk_space
from backend.settings import Settings


def test_health_reports_the_free_space_of_the_data_directory(
    client: TestClient, settings: Settings
) -> None:
    response = client.get("/api/v1/health")
    assert response.status_code == 200
    body = response.json()
    assert body["status"] == "ok" and body["database"] == "ok"
    disk = body["disk"]
    assert disk["path"] == os.fspath(settings.data_dir)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    stat = os.statvfs(settings.data_dir)
    assert 0 < disk["free_bytes"] <= disk["total_bytes"] == stat.f_blocks * stat.f_frsize
    # The same file system, read a moment later: the figure is the live one, not a constant.
    assert abs(disk["free_bytes"] - stat.f_bavail * stat.f_frsize) < 256 << 20


def test_a_data_directory_not_made_yet_reports_the_file_system_it_will_be_on(
    tmp_path: Path,
) -> None:
    missing = disk_space(tmp_path / "not" / "yet")
    here = disk_space(tmp_path)
    assert missing is not None and here is not None
    assert missing.path == os.fspath(tmp_path / "not" / "yet")
    assert missing.total_bytes == here.total_bytes
