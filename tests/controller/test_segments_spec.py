"""The segmented program's spec (issue 13 part 2): SegmentSpec, SessionSpec.segments with its
consistency rules and device caps, total_duration_s, and the spasm response fields."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from controller.device import load_default_device
from controller.fpvc import FPVCParams
from controller.session import (
    DEFAULT_ASSIST_MIN_SPEED_MM_S,
    MAX_SEGMENTS,
    ProgramSpec,
    SafetyConfig,
    SegmentSpec,
    SessionLimitError,
    SessionSpec,
)

LIMITS = load_default_device().limits

PASSIVE = {"training": "passive", "duration_s": 60.0}
ASSISTED = {"training": "active_assisted", "duration_s": 120.0}
ACTIVE = {"training": "active", "duration_s": 300.0}


def segmented(*segments: dict[str, object], **overrides: object) -> SessionSpec:
    data: dict[str, object] = {"session_id": "s-1", "mode": "motomed", "segments": segments}
    data.update(overrides)
    return SessionSpec.model_validate(data)


def test_a_segmented_program_needs_no_duration_and_sums_its_segments() -> None:
    spec = segmented(PASSIVE, ASSISTED, {**ACTIVE, "direction": "cw", "label": "push"})
    assert [s.training for s in spec.segments] == ["passive", "active_assisted", "active"]
    assert spec.segments[2].direction == "cw" and spec.segments[2].label == "push"
    assert spec.duration_s is None and spec.cycle_target is None
    assert spec.total_duration_s() == 480.0
    classic = SessionSpec.model_validate({"session_id": "c", "mode": "motomed", "duration_s": 90})
    assert classic.segments == () and classic.total_duration_s() == 90.0
    by_cycles = SessionSpec.model_validate({"session_id": "c", "mode": "cpm", "cycle_target": 9})
    assert by_cycles.total_duration_s() is None


def test_segment_defaults_come_from_the_program_and_the_stated_minimum() -> None:
    spec = segmented(
        PASSIVE, {**PASSIVE, "speed_mm_s": 80.0}, ASSISTED, {**ASSISTED, "min_speed_mm_s": 35.0},
        program={"passive_speed_mm_s": 40.0},
    )  # fmt: skip
    assert spec.segments[0].passive_speed_mm_s(spec.program) == 40.0
    assert spec.segments[1].passive_speed_mm_s(spec.program) == 80.0
    assert spec.segments[2].assist_min_speed_mm_s() == DEFAULT_ASSIST_MIN_SPEED_MM_S
    assert spec.segments[3].assist_min_speed_mm_s() == 35.0


@pytest.mark.parametrize(
    ("segment", "field"),
    [
        ({**ASSISTED, "speed_mm_s": 50.0}, "speed_mm_s"),
        ({**ACTIVE, "min_speed_mm_s": 20.0}, "min_speed_mm_s"),
        ({**PASSIVE, "min_speed_mm_s": 20.0}, "min_speed_mm_s"),
        ({**PASSIVE, "params": {"f_i_n": 5.0}}, "params"),
        ({**ACTIVE, "duration_s": 0.0}, "duration_s"),
        ({**ACTIVE, "duration_s": 4 * 3600.0 + 1}, "duration_s"),
        ({**ACTIVE, "label": "x" * 61}, "label"),
        ({**ACTIVE, "label": "a\x00b"}, "label"),
        ({**ACTIVE, "training": "sprint"}, "training"),
        ({**ACTIVE, "direction": "up"}, "direction"),
        ({**ACTIVE, "bogus": 1}, "bogus"),
    ],
)
def test_a_bad_segment_is_refused_naming_its_field(segment: dict[str, object], field: str) -> None:
    with pytest.raises(ValidationError) as info:
        SegmentSpec.model_validate(segment)
    assert field in str(info.value)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"duration_s": 60.0}, "duration_s"),
        ({"cycle_target": 10}, "cycle_target"),
        ({"program": {"warmup_s": 30.0}}, "program.warmup_s"),
        ({"program": {"cooldown_s": 30.0}}, "program.cooldown_s"),
        ({"mode": "cpm", "segments": (PASSIVE, {**ACTIVE, "direction": "cw"})},
         "segments.1.direction"),
        ({"segments": ({**ASSISTED, "min_speed_mm_s": 90.0, "params": {"v_max_mm_s": 80.0}},)},
         "segments.0.min_speed_mm_s"),
        ({"segments": tuple([PASSIVE] * (MAX_SEGMENTS + 1))}, "segments"),
    ],
)  # fmt: skip
def test_a_segmented_session_refuses_what_contradicts_its_segments(
    overrides: dict[str, object], field: str
) -> None:
    with pytest.raises(ValidationError) as info:
        segmented(PASSIVE, **overrides)
    assert field in str(info.value)


def test_a_cpm_program_with_segments_takes_no_direction_but_runs() -> None:
    spec = segmented(PASSIVE, ASSISTED, ACTIVE, mode="cpm")
    assert spec.total_duration_s() == 480.0


@pytest.mark.parametrize(
    ("segment", "field"),
    [
        ({**PASSIVE, "speed_mm_s": 200.0}, "segments.1.speed_mm_s"),
        ({**ASSISTED, "min_speed_mm_s": 170.0, "params": {"v_max_mm_s": 180.0}},
         "segments.1.min_speed_mm_s"),
        ({**ACTIVE, "params": {"v_max_mm_s": 180.0}}, "segments.1.params.v_max_mm_s"),
    ],
)  # fmt: skip
def test_segment_speeds_are_checked_against_the_device_caps(
    segment: dict[str, object], field: str
) -> None:
    spec = segmented(PASSIVE, segment)
    with pytest.raises(SessionLimitError) as info:
        spec.validate_against(LIMITS)
    assert info.value.field == field
    assert "max_pedal_speed_mm_s" in str(info.value)
    segmented(PASSIVE, ACTIVE).validate_against(LIMITS)


def test_spasm_response_defaults_and_bounds() -> None:
    safety = SafetyConfig()
    assert (safety.spasm_response, safety.spasm_release_mm, safety.spasm_release_speed_mm_s) == (
        "hold", 20.0, 10.0,
    )  # fmt: skip
    assert SafetyConfig(spasm_response="reverse").spasm_response == "reverse"
    for bad in ({"spasm_response": "flee"}, {"spasm_release_mm": 0.0},
                {"spasm_release_speed_mm_s": 0.0}, {"spasm_release_speed_mm_s": 60.0}):  # fmt: skip
        with pytest.raises(ValidationError) as info:
            SafetyConfig.model_validate(bad)
        assert next(iter(bad)) in str(info.value)


def test_segments_round_trip_through_a_dump() -> None:
    spec = segmented(PASSIVE, {**ASSISTED, "params": FPVCParams(f_i_n=4.0).model_dump()},
                     program=ProgramSpec(passive_speed_mm_s=60.0).model_dump())  # fmt: skip
    again = SessionSpec.model_validate(spec.model_dump(mode="json"))
    assert again == spec
