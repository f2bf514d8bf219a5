"""Parquet exports: read back with pyarrow and compared value by value with the stored chunks."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from sqlalchemy.orm import Session

from backend import parquet_export
from backend.parquet_export import category_name, flag_names
from controller.robot.base import RobotFlags
from controller.states import PHASE_CODES, STATE_CODES
from controller.telemetry import TELEMETRY_COLUMNS
from helrr.cli import main
from tests.backend.conftest import UserClient
from tests.backend.test_cohort import cli_env  # noqa: F401 - the command's environment
from tests.backend.test_exports import _record
from tests.factories import make_robot, make_subject


def test_category_names_keep_unknown_codes() -> None:
    assert category_name(STATE_CODES, STATE_CODES["running"]) == "running"
    assert category_name(PHASE_CODES, 200) == "code-200"


def test_flag_names_name_every_set_bit() -> None:
    assert flag_names(0) == ""
    both = int(RobotFlags.ENABLED | RobotFlags.SIMULATED)
    assert flag_names(both) == "enabled+simulated"
    assert flag_names(1 << 17) == "bit17"


def test_parquet_holds_every_value_with_types_units_and_categories(
    researcher_client: UserClient, db: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(parquet_export, "ROW_GROUP_ROWS", 120)  # several row groups
    row, stored = _record(db, make_subject(db, code="PQ-1"), make_robot(db, name="pq-robot"), 5)
    response = researcher_client.get(f"/api/v1/sessions/{row.id}/export.parquet")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/vnd.apache.parquet"
    assert f'filename="session-{row.id}.parquet"' in response.headers["content-disposition"]
    file = pq.ParquetFile(io.BytesIO(response.content))
    assert file.metadata.num_rows == 250 and file.metadata.num_row_groups == 3
    table = file.read()
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    assert meta["helrr.format"] == "helrr-telemetry-parquet-v1"
    assert meta["helrr.session_id"] == str(row.id) and meta["helrr.subject_code"] == "PQ-1"
    assert meta["helrr.robot"] == "pq-robot"
    assert meta["helrr.checksum"] == row.checksum and len(row.checksum or "") == 64
    assert json.loads(meta["helrr.params_at_start"]) == row.params_at_start
    for column in TELEMETRY_COLUMNS:
        field = table.schema.field(column.name)
        assert field.metadata[b"unit"].decode() == column.unit
        values = table.column(column.name)
        if column.name in ("state", "phase"):
            codes = STATE_CODES if column.name == "state" else PHASE_CODES
            assert values.to_pylist() == [category_name(codes, int(c)) for c in stored[column.name]]
            continue
        got = values.to_numpy()
        assert got.dtype == np.dtype(column.dtype).newbyteorder("=")
        np.testing.assert_array_equal(got, stored[column.name])  # NaN included, bit for bit
    assert table.column("flag_names").to_pylist() == [flag_names(int(f)) for f in stored["flags"]]
    # Categories read back as pandas categoricals where pandas is present.
    assert str(table.schema.field("state").type) == (
        "dictionary<values=string, indices=int16, ordered=0>"
    )


@pytest.mark.usefixtures("cli_env")
def test_cli_export_parquet(
    db: Session, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    row, stored = _record(db, make_subject(db, code="PQ-2"), None, 3)
    out = tmp_path / "exports" / "s.parquet"
    assert main(["export", "parquet", "--session", str(row.id), "--out", str(out)]) == 0
    assert "150 samples" in capsys.readouterr().out
    table = pq.read_table(out)
    np.testing.assert_array_equal(table.column("tick").to_numpy(), stored["tick"])
    assert not out.with_name("s.parquet.part").exists()
    assert main(["export", "parquet", "--session", "999999", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--session: no session with id 999999" in err
