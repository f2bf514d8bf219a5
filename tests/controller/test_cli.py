"""Tests of the controller's commands on the ``helrr`` command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from helrr.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    status, out, _ = _run(capsys, *argv, "--json")
    assert status == 0
    document: dict[str, Any] = json.loads(out)
    return document


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--start=0,-670,2000"], "--start (0, -670, 2000) mm is outside the workspace"),
        (["--start", "0,-670"], "--start must be three numbers"),
        (["--start", "a,b,c"], "--start must be three numbers"),
        (["--start=0,-855,410", "--mode", "cpm"], "position-error bound"),
        (["--start=0,-670,600", "--mode", "walk"], "--mode must be 'motomed' or 'cpm'"),
        (["--start=0,-670,600", "--direction", "up"], "--direction must be 'ccw' or 'cw'"),
        (["--k-l", "-1"], "--k-l: Input should be greater than 0"),
        (["--f-i", "-3"], "--f-i: Input should be greater than or equal to 0"),
        (["--k-n", "50"], "--k-n: Input should be less than or equal to 10"),
        (["--v-lm", "301"], "--v-lm: Input should be less than or equal to 300"),
        (["--params", "turbo"], "--params: unknown preset 'turbo' (known: default, paper-literal)"),
        (["--period", "0.003"], "--period must be one of 0.002, 0.005, 0.01 s"),
        (["--duration", "-1"], "--duration must be a number of seconds"),
        (["--compare", "--feedforward"], "--compare already runs"),
    ],
)
@pytest.mark.parametrize("experiment", ["trajectory", "force-velocity"])
def test_bad_input_is_one_line_naming_the_problem_and_status_2(
    capsys: pytest.CaptureFixture[str], experiment: str, argv: list[str], needle: str
) -> None:
    status, out, err = _run(capsys, "experiment", experiment, *argv)
    assert status == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("helrr experiment: error: ")
    assert needle in lines[0]


def test_the_command_exits_2_with_one_line_in_a_real_process(tmp_path: Path) -> None:
    completed = subprocess.run(
        [sys.executable, "-m", "helrr", "experiment", "trajectory", "--start=0,-670,2000"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        check=False,
    )
    assert completed.returncode == 2
    assert completed.stdout == ""
    assert completed.stderr.count("\n") == 1
    assert "Traceback" not in completed.stderr
    assert "--start (0, -670, 2000) mm is outside the workspace" in completed.stderr


def test_trajectory_json_has_the_contract_fields(capsys: pytest.CaptureFixture[str]) -> None:
    document = _json(capsys, "experiment", "trajectory", "--duration", "0.5", "--seed", "2")
    assert document["experiment"] == "trajectory"
    assert document["duration_s"] == 0.5 and document["seed"] == 2
    assert document["period_s"] == 0.002
    assert document["params"]["k_l_mm_per_n_s"] == 7.5
    cases = document["cases"]
    assert [c["name"] for c in cases] == [
        "circle-outside",
        "circle-inside",
        "line-above",
        "line-below",
    ]
    initial = {c["name"]: c["initial_error_mm"] for c in cases}
    assert initial == pytest.approx(
        {"circle-outside": 50.0, "circle-inside": -50.0, "line-above": -93.57,
         "line-below": 89.49},
        abs=0.01,
    )  # fmt: skip
    for case in cases:
        for key in (
            "mode",
            "start_mm",
            "initial_error_mm",
            "time_to_5mm_s",
            "time_to_10pct_s",
            "rms_error_after_4s_mm",
            "max_abs_error_after_4s_mm",
            "feedforward",
        ):
            assert key in case, key
        assert case["feedforward"] is False
        assert case["final_state"] == "stopped" and case["finished"] is True
        assert case["end_reason"] == "program complete" and case["safety_events"] == []
        # Half a second is too short to converge or to have a steady window.
        assert case["time_to_5mm_s"] is None
        assert case["rms_error_after_4s_mm"] is None
    assert cases[0]["mode"] == "motomed" and cases[2]["mode"] == "cpm"
    assert cases[0]["start_mm"] == [0.0, -670.0, 620.0]


def test_trajectory_overrides_and_custom_start(capsys: pytest.CaptureFixture[str]) -> None:
    document = _json(
        capsys,
        "experiment",
        "trajectory",
        "--duration",
        "0.3",
        "--period",
        "0.01",
        "--start=0,-700,300",
        "--mode",
        "cpm",
        "--params",
        "paper-literal",
        "--k-n",
        "2",
        "--feedforward",
    )
    params = document["params"]
    assert params["k_l_mm_per_n_s"] == 0.75 and params["v_lm_mm_s"] == 7.0
    assert params["k_n_per_s"] == 2.0 and params["feedforward"] is True
    assert document["period_s"] == 0.01
    (case,) = document["cases"]
    assert case["name"] == "custom-cpm" and case["mode"] == "cpm"
    assert case["start_mm"] == [0.0, -700.0, 300.0]
    assert case["feedforward"] is True
    assert case["paper_time_s"] is None and case["direction"] is None


def test_trajectory_compare_runs_both_variants(capsys: pytest.CaptureFixture[str]) -> None:
    document = _json(capsys, "experiment", "trajectory", "--duration", "0.3", "--compare")
    flags = [(c["name"], c["feedforward"]) for c in document["cases"]]
    assert len(flags) == 8
    assert sorted(flags) == sorted({(name, ff) for name, _ in flags for ff in (False, True)})
    assert document["feedforward_variants"] == [False, True]


def test_trajectory_table_and_compare_table(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = _run(capsys, "experiment", "trajectory", "--duration", "0.3")
    assert status == 0
    assert "circle-outside" in out and "line-below" in out and "+50.00" in out
    status, out, _ = _run(capsys, "experiment", "trajectory", "--duration", "0.3", "--compare")
    assert status == 0
    assert "t plain" in out and "RMS≥4s ff" in out
    assert out.count("circle-inside") == 1


def test_force_velocity_json_and_table(capsys: pytest.CaptureFixture[str]) -> None:
    document = _json(capsys, "experiment", "force-velocity", "--duration", "1.0")
    assert document["experiment"] == "force-velocity"
    names = [c["name"] for c in document["cases"]]
    assert names == ["motomed-cw", "motomed-ccw", "cpm-forward", "cpm-backward"]
    for case in document["cases"]:
        assert case["final_state"] == "stopped"
        assert case["map_lag_s"] is not None
        assert case["mean_actual_speed_mm_s"] > 0.0
    assert document["cases"][0]["direction"] == "cw"
    status, out, _ = _run(capsys, "experiment", "force-velocity", "--duration", "0.3")
    assert status == 0
    assert "motomed-ccw" in out and "map RMS" in out


@pytest.mark.slow
def test_plots_are_written(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _, _ = _run(
        capsys, "experiment", "trajectory", "--duration", "0.4", "--compare", "--plots",
        str(tmp_path),
    )  # fmt: skip
    assert status == 0
    status, _, _ = _run(
        capsys, "experiment", "force-velocity", "--duration", "0.6", "--plots", str(tmp_path)
    )
    assert status == 0
    expected = {
        "fig5_motomed_trajectory.png",
        "fig6_cpm_trajectory.png",
        "fig5_motomed_trajectory_feedforward.png",
        "fig6_cpm_trajectory_feedforward.png",
        "feedforward_comparison.png",
        "fig7_motomed_force_velocity.png",
        "fig8_cpm_force_velocity.png",
        "eq20_speed_map.png",
    }
    assert {p.name for p in tmp_path.iterdir()} == expected
    for name in expected:
        data = (tmp_path / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name


@pytest.mark.slow
def test_custom_start_plot(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _, _ = _run(
        capsys, "experiment", "trajectory", "--duration", "0.3", "--start=0,-670,600",
        "--plots", str(tmp_path),
    )  # fmt: skip
    assert status == 0
    assert [p.name for p in tmp_path.iterdir()] == ["custom_trajectory.png"]


def test_controller_help_states_the_defaults_the_code_uses(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The help text is built from the code's defaults (it once said the streak was 3 while the
    code used 10): every default printed is the one the options and the loop really take."""
    import re

    from controller.arming import DEFAULT_ARM_AFTER_TICKS
    from controller.link.runner import ControllerOptions
    from controller.session import SafetyConfig

    with pytest.raises(SystemExit):
        main(["controller", "--help"])
    text = " ".join(capsys.readouterr().out.split()).split("options:", 1)[1]
    safety = SafetyConfig()
    options = ControllerOptions(
        device_path=Path("x.toml"), backend_url="http://h", token="t", data_dir=Path("d")
    )

    def default_of(option: str) -> str:
        match = re.search(re.escape(option) + r" \S+ (.*?)(?= --|$)", text)
        assert match, f"{option} not in the help"
        found = re.findall(r"\(([^()]*)\)\s*$", match.group(1))
        assert found, f"no default stated for {option}: {match.group(1)!r}"
        return found[-1].split(";")[0].split(" s")[0].strip()

    assert default_of("--max-missed-deadlines") == str(safety.max_missed_deadlines)
    assert float(default_of("--stale-periods")) == safety.stale_periods
    assert float(default_of("--period")) == options.period_s
    assert float(default_of("--watchdog")) == options.watchdog_s
    assert float(default_of("--link-hold")) == options.link_hold_s
    assert int(default_of("--view-port")) == options.view_port
    assert int(default_of("--arm-after-ticks")) == options.arm_after_ticks
    assert options.arm_after_ticks == DEFAULT_ARM_AFTER_TICKS
    assert float(default_of("--journal-reserve")) == options.journal_reserve_s
