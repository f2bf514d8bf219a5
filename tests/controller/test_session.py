from __future__ import annotations

import dataclasses
import math

import pytest
from pydantic import ValidationError

from controller.device import HardLimits, load_default_device
from controller.fpvc import DEFAULT_PARAMS, FPVCParams
from controller.session import (
    ProgramSpec,
    SafetyConfig,
    SessionLimitError,
    SessionSpec,
    TrajectorySpec,
)
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Circle, Line
from helrr.cli import describe_error

DEVICE = load_default_device()
LIMITS = DEVICE.limits


def spec(**overrides: object) -> SessionSpec:
    data: dict[str, object] = {"session_id": "s-1", "mode": "motomed", "duration_s": 60.0}
    data.update(overrides)
    return SessionSpec.model_validate(data)


def test_defaults_are_the_papers_paths_and_parameters() -> None:
    motomed = spec()
    assert motomed.trajectory.kind == "circle"
    circle = motomed.trajectory.build()
    assert isinstance(circle, Circle)
    assert circle.center == DEFAULT_CIRCLE.center
    assert circle.radius_mm == DEFAULT_CIRCLE.radius_mm
    assert motomed.params == DEFAULT_PARAMS
    assert motomed.period_s == 0.002
    assert motomed.direction == "ccw"

    cpm = spec(mode="cpm")
    line = cpm.trajectory.build()
    assert isinstance(line, Line)
    assert line.point == DEFAULT_LINE.point
    assert line.direction == pytest.approx(DEFAULT_LINE.direction)
    assert line.length_mm == DEFAULT_LINE.length_mm


def test_custom_paths_build() -> None:
    circle = TrajectorySpec(kind="circle", center_mm=(0.0, -660.0, 480.0), radius_mm=80.0).build()
    assert circle.kind == "circle"
    assert circle.signed_error((0.0, -660.0, 480.0 + 90.0)) == pytest.approx(10.0)
    line = TrajectorySpec(
        kind="line", start_mm=(0.0, -800.0, 300.0), inclination_deg=0.0, length_mm=200.0
    ).build()
    assert line.length_mm == 200.0
    assert line.tangent((0.0, -700.0, 300.0)) == pytest.approx((0.0, 1.0, 0.0))


def test_json_round_trip() -> None:
    original = spec(
        cycle_target=20,
        program={"warmup_s": 10, "cooldown_s": 5, "passive_speed_mm_s": 40},
        safety={"spasm_threshold_n": 100, "mcf_limit_n": 200},
        params={"f_i_n": 12.0},
        period_s=0.005,
    )
    assert SessionSpec.model_validate_json(original.model_dump_json()) == original
    assert original.program == ProgramSpec(warmup_s=10, cooldown_s=5, passive_speed_mm_s=40)
    assert original.params == FPVCParams(f_i_n=12.0)


@pytest.mark.parametrize("period", [0.002, 0.005, 0.01])
def test_allowed_periods(period: float) -> None:
    assert spec(period_s=period).ticks(1.0) == round(1.0 / period)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"period_s": 0.003}, "period_s must be one of"),
        ({"duration_s": None}, "duration_s or cycle_target"),
        ({"mode": "cpm", "trajectory": {"kind": "circle"}}, "trajectory.kind must be 'line'"),
        ({"trajectory": {"kind": "line"}}, "trajectory.kind must be 'circle'"),
        ({"trajectory": {"kind": "circle", "length_mm": 100}}, "length_mm does not apply"),
        ({"trajectory": {"kind": "line", "radius_mm": 90}}, "radius_mm does not apply"),
        ({"duration_s": -1.0}, "duration_s"),
        ({"duration_s": math.nan}, "duration_s"),
        ({"cycle_target": 0}, "cycle_target"),
        ({"session_id": ""}, "session_id"),
        ({"session_id": "bad id"}, "session_id"),
        ({"direction": "up"}, "direction"),
        ({"mode": "walk"}, "mode"),
        ({"surprise": 1}, "surprise"),
        ({"program": {"warmup_s": -1}}, "program.warmup_s"),
        ({"safety": {"spasm_pause_s": 0.0}}, "safety.spasm_pause_s"),
        ({"safety": {"spasm_threshold_n": 150, "mcf_limit_n": 150}}, "spasm_threshold_n"),
        ({"params": {"k_n_per_s": 0}}, "params.k_n_per_s"),
        ({"trajectory": {"kind": "circle", "radius_mm": 10}}, "trajectory.radius_mm"),
        ({"mode": "cpm", "trajectory": {"kind": "line", "length_mm": 20}}, "trajectory.length_mm"),
    ],
)
def test_bad_values_name_the_field(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(ValidationError) as info:
        spec(**overrides)
    assert field in describe_error(info.value)


def test_models_are_frozen() -> None:
    session = spec()
    with pytest.raises(ValidationError):
        session.duration_s = 10.0  # type: ignore[misc]


def test_default_session_passes_the_default_device() -> None:
    spec().validate_against(LIMITS)
    spec().validate_for(DEVICE)
    spec(mode="cpm").validate_for(DEVICE)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"params": {"v_max_mm_s": LIMITS.max_pedal_speed_mm_s + 1}}, "params.v_max_mm_s"),
        (
            {"program": {"passive_speed_mm_s": LIMITS.max_pedal_speed_mm_s + 1}},
            "program.passive_speed_mm_s",
        ),
        ({"safety": {"mcf_limit_n": LIMITS.max_mcf_n + 1}}, "safety.mcf_limit_n"),
        (
            {"safety": {"max_position_error_mm": LIMITS.max_position_error_mm + 1}},
            "safety.max_position_error_mm",
        ),
        ({"safety": {"spasm_threshold_n": LIMITS.max_mcf_n}}, "safety.spasm_threshold_n"),
    ],
)
def test_values_beyond_hard_caps_are_refused(overrides: dict[str, object], field: str) -> None:
    session = spec(**overrides)
    with pytest.raises(SessionLimitError) as info:
        session.validate_against(LIMITS)
    assert info.value.field == field
    assert describe_error(info.value).startswith(field)


def test_values_at_the_caps_are_accepted() -> None:
    spec(
        params={"v_max_mm_s": LIMITS.max_pedal_speed_mm_s},
        program={"passive_speed_mm_s": LIMITS.max_pedal_speed_mm_s},
        safety={
            "mcf_limit_n": LIMITS.max_mcf_n,
            "max_position_error_mm": LIMITS.max_position_error_mm,
        },
    ).validate_against(LIMITS)


def test_unreachable_or_stroke_violating_paths_are_refused() -> None:
    far = spec(trajectory={"kind": "circle", "center_mm": (0.0, -2000.0, 470.0)})
    with pytest.raises(SessionLimitError, match="unreachable") as info:
        far.validate_for(DEVICE)
    assert info.value.field == "trajectory"
    # Reachable, but actuator strokes run out well before this circle closes.
    big = spec(trajectory={"kind": "circle", "radius_mm": 350.0})
    with pytest.raises(SessionLimitError) as info:
        big.validate_for(DEVICE)
    assert info.value.field == "trajectory"


def test_effective_limits_stay_within_the_hard_caps() -> None:
    limits = dataclasses.replace(LIMITS, max_mcf_n=200.0, max_position_error_mm=90.0)
    default = SafetyConfig()
    assert default.effective_mcf_limit_n(limits) == 200.0
    assert default.effective_position_error_mm(limits) == 90.0
    own = SafetyConfig(mcf_limit_n=150.0, max_position_error_mm=60.0)
    assert own.effective_mcf_limit_n(limits) == 150.0
    assert own.effective_position_error_mm(limits) == 60.0
    loose = SafetyConfig(mcf_limit_n=400.0, max_position_error_mm=500.0)
    assert loose.effective_mcf_limit_n(limits) == 200.0
    assert loose.effective_position_error_mm(limits) == 90.0
    assert isinstance(limits, HardLimits)


def test_other_kinds_fields_may_only_carry_their_defaults() -> None:
    dumped = TrajectorySpec(kind="circle").model_dump()
    assert dumped["length_mm"] == 250.0
    assert TrajectorySpec.model_validate(dumped) == TrajectorySpec(kind="circle")
    with pytest.raises(ValidationError, match="inclination_deg does not apply"):
        TrajectorySpec.model_validate({**dumped, "inclination_deg": 5.0})
