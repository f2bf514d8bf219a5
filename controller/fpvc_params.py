"""The FPVC strategy's parameters (controller.fpvc has the strategy and its references).

A pydantic model, kept out of ``controller.fpvc`` so that the planner itself can be compiled
(mypyc cannot compile a pydantic model's class body); ``controller.fpvc`` re-exports every name.
"""

from __future__ import annotations

from typing import Final

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DEFAULT_PARAMS", "MAX_K_N_PER_S", "PAPER_LITERAL_PARAMS", "PRESETS", "FPVCParams"]

MAX_K_N_PER_S: Final = 10.0
"""Upper bound on k_n (1/s). The normal loop with a first-order actuator lag τ is
k_n / (s (τ s + 1)), with damping ratio ζ = 1 / (2 √(k_n τ)); k_n ≤ 10 s⁻¹ keeps ζ ≥ 0.71 for
τ = 50 ms, and with control periods up to 10 ms keeps k_n·T ≤ 0.1, far inside the sampled
loop's bound k_n·T < 1 for a monotone approach."""


class FPVCParams(BaseModel):
    """FPVC strategy parameters; immutable, every field with its unit and allowed range."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    f_i_n: float = Field(
        default=10.0,
        ge=0.0,
        le=100.0,
        description="Initial threshold F_i, N (0–100): |MCF| at or below it gives no "
        "tangential speed (Eq. 13).",
    )
    k_l_mm_per_n_s: float = Field(
        default=7.5,
        gt=0.0,
        le=50.0,
        description="Linear segment slope k_l, mm/(N·s) (> 0, ≤ 50): tangential speed per "
        "newton above F_i (Eq. 14).",
    )
    v_lm_mm_s: float = Field(
        default=70.0,
        gt=0.0,
        le=300.0,
        description="Maximum linear velocity V_lm, mm/s (> 0, ≤ 300): where the linear segment "
        "hands over to the parabola (Eqs. 15, 19).",
    )
    k_n_per_s: float = Field(
        default=1.0,
        gt=0.0,
        le=MAX_K_N_PER_S,
        description="Normal velocity coefficient k_n, 1/s (> 0, ≤ 10): normal speed per mm of "
        "distance from the path (Eq. 12); the bound keeps the lagged loop well damped.",
    )
    v_max_mm_s: float = Field(
        default=150.0,
        gt=0.0,
        le=300.0,
        description="Speed cap, mm/s (> 0, ≤ 300): caps |V_t| and the total desired pedal speed.",
    )
    end_approach_s: float = Field(
        default=0.1,
        ge=0.0,
        le=2.0,
        description="CPM end approach time constant, s (0–2): near a segment end the speed "
        "toward it is at most remaining distance / end_approach_s; 0 stops hard at the end.",
    )
    feedforward: bool = Field(
        default=False,
        description="Add the lag/curvature feed-forward (beyond the paper; see controller.fpvc).",
    )
    actuator_lag_s: float = Field(
        default=0.051,
        ge=0.0,
        le=0.2,
        description="Feed-forward lead time τ, s (0–0.2): the actuators' velocity-loop lag plus "
        "half the control period (default: 50 ms simulator lag + 1 ms at 500 Hz).",
    )
    feedforward_normal: bool = Field(
        default=True,
        description="With feedforward on, also lead the normal loop (else only the curvature "
        "term).",
    )


DEFAULT_PARAMS: Final = FPVCParams()
"""The paper's values read in cm (k_l 7.5 mm/(N·s), V_lm 70 mm/s), F_i 10 N, k_n 1.0 s⁻¹."""

PAPER_LITERAL_PARAMS: Final = FPVCParams(f_i_n=10.0, k_l_mm_per_n_s=0.75, v_lm_mm_s=7.0)
"""The paper's printed k_l = 0.75 mm/(N·s), V_lm = 7 mm/s (too slow for its own cadence)."""

PRESETS: Final[dict[str, FPVCParams]] = {
    "default": DEFAULT_PARAMS,
    "paper-literal": PAPER_LITERAL_PARAMS,
}
