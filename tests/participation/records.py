"""Session records for participation tests, made from a known rule (no simulation).

Each subject has a preferred effort; a session's effort follows the FPVC parameters the way the
virtual patient's does (harder with a lower k_l or V_lm, a higher F_i), its features follow the
effort, and its score is the ordinal cut of log(effort / preferred) / tolerance plus noise —
the virtual patient's hidden model in miniature. Tests know the truth, so they can check
that a model learns it and that cross-validation does not flatter it.
"""

from __future__ import annotations

import math

import numpy as np

from participation.dataset import Mode, SessionRecord

LEVELS = {
    "k_l_mm_per_n_s": (5.0, 6.25, 7.5, 8.75, 10.0),
    "f_i_n": (2.0, 6.0, 10.0, 14.0, 18.0),
    "v_lm_mm_s": (30.0, 50.0, 70.0, 90.0, 110.0),
}
DEFAULTS = {"k_l_mm_per_n_s": 7.5, "f_i_n": 10.0, "v_lm_mm_s": 70.0}
CUTS = (-1.5, -0.5, 0.5, 1.5)


def effort_n(k_l: float, f_i: float, v_lm: float, mode: Mode) -> float:
    """Mean force needed at the parameters (the shape of the simulator's, roughly), N."""
    speed = 84.0 if mode == "motomed" else 104.0
    # Inverse of the Eq. 20 parabola for the cadence's speed, plus F_i.
    return f_i + speed * speed / (k_l * v_lm) * 0.55 + 4.0


def score_of(effort: float, preferred_n: float, tolerance: float, noise: float) -> int:
    latent = math.log(effort / preferred_n) / tolerance + noise
    return 1 + sum(1 for cut in CUTS if latent > cut)


def sweep_records(
    subject: str,
    *,
    preferred_n: float,
    tolerance: float = 0.2,
    answer_noise: float = 0.2,
    feature_noise: float = 0.03,
    repeats: int = 1,
    seed: int = 0,
    start_id: int = 0,
) -> list[SessionRecord]:
    """The paper's sweep (2 modes × 3 parameters × 5 levels) ``repeats`` times for a subject."""
    rng = np.random.default_rng(seed)
    records = []
    for _ in range(repeats):
        for mode in ("motomed", "cpm"):
            for name, levels in LEVELS.items():
                for level in levels:
                    params = {**DEFAULTS, name: level}
                    effort = effort_n(params["k_l_mm_per_n_s"], params["f_i_n"],
                                      params["v_lm_mm_s"], mode)  # fmt: skip
                    mav = effort * math.exp(feature_noise * rng.standard_normal())
                    rms = 1.012 * mav
                    cycles = 8 if mode == "motomed" else 10
                    records.append(
                        SessionRecord(
                            session_id=start_id + len(records),
                            subject=subject,
                            mode=mode,
                            mav_n=mav,
                            rms_n=rms,
                            var_n2=rms * rms * 1.0002,
                            zc=2 * cycles - int(rng.integers(0, 2)),
                            score=score_of(
                                effort,
                                preferred_n,
                                tolerance,
                                answer_noise * float(rng.standard_normal()),
                            ),
                            active_s=60.0,
                            **params,
                        )
                    )
    return records
