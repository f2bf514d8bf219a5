"""``helrr participation figures``: the paper's Figs. 9–11 from stored sessions."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy.orm import Session

from helrr.cli import main
from tests.backend.test_cohort import cli_env  # noqa: F401 - the command's environment
from tests.backend.test_participation_service import _store
from tests.factories import make_subject

PNG = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG, f"{path} is not a PNG"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.mark.usefixtures("cli_env")
def test_figures_are_drawn_from_the_stored_sweeps(
    db: Session, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first = make_subject(db, code="FIG-01")
    second = make_subject(db, code="FIG-02")
    _store(db, first, preferred_n=25.0, seed=1)
    _store(db, second, preferred_n=18.0, seed=2)
    out = tmp_path / "plots"
    assert main(["participation", "figures", "--plots", str(out), "--model", "ridge"]) == 0
    printed = capsys.readouterr().out.split()
    names = sorted(Path(p).name for p in printed)
    assert names == [
        "fig10_cpm_features_FIG-01.png",
        "fig11_predicted_vs_actual_ridge.png",
        "fig9_motomed_features_FIG-01.png",
    ]
    for path in printed:
        width, height = _png_size(Path(path))
        assert width >= 800 and height >= 400
    # --subject draws the sweeps of the subject asked for.
    assert main(["participation", "figures", "--plots", str(out), "--subject", "FIG-02",
                 "--model", "majority"]) == 0  # fmt: skip
    assert "fig9_motomed_features_FIG-02.png" in capsys.readouterr().out


@pytest.mark.usefixtures("cli_env")
def test_figures_bad_input_is_one_line(
    db: Session, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["participation", "figures", "--plots", str(tmp_path)]) == 2
    assert "no completed session with a questionnaire answer" in capsys.readouterr().err
    subject = make_subject(db, code="FIG-03")
    _store(db, subject, preferred_n=25.0, seed=1, n=8)  # 8 MOTomed k_l/F_i tasks: no V_lm sweep
    assert main(["participation", "figures", "--plots", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "motomed: 1 level(s) of v_lm_mm_s" in err
    a_file = tmp_path / "file.png"
    a_file.write_bytes(b"")
    assert main(["participation", "figures", "--plots", str(a_file)]) == 2
    assert "--plots:" in capsys.readouterr().err
