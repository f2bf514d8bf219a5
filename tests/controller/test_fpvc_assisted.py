"""Active-assisted planning: FPVC with a minimum assisting speed (issue 13 part 2)."""

from __future__ import annotations

import pytest

from controller.fpvc import (
    DEFAULT_PARAMS,
    FPVCParams,
    assisted_tangential_speed,
    plan_assisted_velocity,
    plan_velocity,
)
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

ON_CIRCLE = DEFAULT_CIRCLE.point_at(0.3)
OFF_CIRCLE = (0.0, -640.0, 590.0)  # a few mm off the circle: a normal pull to keep


@pytest.mark.parametrize(
    ("v_t", "heading", "expected"),
    [
        (0.0, 1.0, 20.0),  # no push: the minimum, along the heading
        (0.0, -1.0, -20.0),
        (-0.0, 1.0, 20.0),
        (5.0, -1.0, 20.0),  # a slow push keeps its own direction, raised to the minimum
        (-5.0, 1.0, -20.0),
        (20.0, 1.0, 20.0),
        (85.0, 1.0, 85.0),  # a strong push: FPVC's speed unchanged
        (-85.0, 1.0, -85.0),
    ],
)
def test_the_tangential_speed_never_falls_below_the_minimum(
    v_t: float, heading: float, expected: float
) -> None:
    assert assisted_tangential_speed(v_t, 20.0, heading) == expected


def test_zero_force_moves_at_the_minimum_in_the_motomed_direction() -> None:
    for direction, sign in (("ccw", 1.0), ("cw", -1.0)):
        planned = plan_assisted_velocity(ON_CIRCLE, 0.0, DEFAULT_CIRCLE, DEFAULT_PARAMS,
                                         direction, 25.0)  # type: ignore[arg-type]  # fmt: skip
        assert planned.v_t_mm_s == pytest.approx(sign * 25.0)


def test_a_strong_force_plans_exactly_what_fpvc_plans() -> None:
    fpvc = plan_velocity(OFF_CIRCLE, 60.0, DEFAULT_CIRCLE, DEFAULT_PARAMS, "ccw")
    assert fpvc.v_t_mm_s > 25.0
    assisted = plan_assisted_velocity(OFF_CIRCLE, 60.0, DEFAULT_CIRCLE, DEFAULT_PARAMS, "ccw", 25.0)
    assert assisted == fpvc


def test_the_normal_velocity_is_untouched() -> None:
    fpvc = plan_velocity(OFF_CIRCLE, 0.0, DEFAULT_CIRCLE, DEFAULT_PARAMS, "ccw")
    assisted = plan_assisted_velocity(OFF_CIRCLE, 0.0, DEFAULT_CIRCLE, DEFAULT_PARAMS, "ccw", 25.0)
    assert fpvc.v_n_mm_s > 1.0 and assisted.v_n_mm_s == fpvc.v_n_mm_s
    # The total is FPVC's normal part plus the minimum along the tangent.
    normal = [t - s for t, s in zip(fpvc.total_mm_s, fpvc.tangential_mm_s, strict=True)]
    again = [t - s for t, s in zip(assisted.total_mm_s, assisted.tangential_mm_s, strict=True)]
    assert again == pytest.approx(normal, abs=1e-12)
    assert assisted.v_t_mm_s == pytest.approx(25.0)


def test_the_minimum_stays_within_the_speed_cap_and_brakes_at_a_line_end() -> None:
    slow = FPVCParams(v_max_mm_s=15.0)
    planned = plan_assisted_velocity(ON_CIRCLE, 0.0, DEFAULT_CIRCLE, slow, "ccw", 25.0)
    assert planned.v_t_mm_s == pytest.approx(15.0)
    middle = DEFAULT_LINE.point_at(0.5)
    forward = plan_assisted_velocity(middle, 0.0, DEFAULT_LINE, DEFAULT_PARAMS, "ccw", 25.0,
                                     cpm_heading=1)  # fmt: skip
    back = plan_assisted_velocity(middle, 0.0, DEFAULT_LINE, DEFAULT_PARAMS, "ccw", 25.0,
                                  cpm_heading=-1)  # fmt: skip
    assert (forward.v_t_mm_s, back.v_t_mm_s) == pytest.approx((25.0, -25.0))
    at_end = DEFAULT_LINE.point_at(1.0)
    stopped = plan_assisted_velocity(at_end, 0.0, DEFAULT_LINE, DEFAULT_PARAMS, "ccw", 25.0,
                                     cpm_heading=1)  # fmt: skip
    assert stopped.v_t_mm_s == 0.0
