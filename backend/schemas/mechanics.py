"""A session's mechanical work and mean power (``backend.session_summary.MechanicsTally``)."""

from __future__ import annotations

from pydantic import Field

from backend.schemas.common import ResponseModel


class SessionMechanicsPublic(ResponseModel):
    """The patient's mechanical output over the active phase, from the stored telemetry."""

    session_id: int
    work_j: float = Field(description="work: Σ |F|·|ΔP| over the active phase, J")
    mean_power_w: float | None = Field(
        description="mean mechanical power, W (work over the active time; null without one)"
    )
    active_s: float = Field(description="the active time the work covers, s")
    n_samples: int = Field(description="stored samples read")
