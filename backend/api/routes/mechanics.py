"""``GET /sessions/{id}/mechanics``: the patient's mechanical work and mean power over the
active phase (force × pedal speed), read from the stored telemetry (every sample, chunk by
chunk; ``backend.session_summary.MechanicsTally``). Audited ``session.mechanics.read``."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import CurrentUser, IdPath, SessionDep
from backend.api.routes.sessions import get_session_or_404
from backend.audit import record_audit
from backend.schemas.mechanics import SessionMechanicsPublic
from backend.session_summary import MechanicsTally
from backend.telemetry.reads import iter_samples

router = APIRouter(prefix="/sessions", tags=["sessions"])

COLUMNS = ("tick", "t_s", "pedal_x_mm", "pedal_y_mm", "pedal_z_mm", "mcf_filtered_n", "phase")


@router.get("/{session_id}/mechanics", response_model=SessionMechanicsPublic)
def read_mechanics(session_id: IdPath, user: CurrentUser, db: SessionDep) -> SessionMechanicsPublic:
    """Work (J) and mean power (W) of the session's active phase, from all stored samples."""
    row = get_session_or_404(db, session_id)
    record_audit(
        db, actor=user, action="session.mechanics.read", object_type="session", object_id=row.id
    )
    db.commit()
    tally = MechanicsTally()
    n_samples = 0
    for block in iter_samples(db=db, session_id=row.id, columns=COLUMNS):
        tally.add(block)
        n_samples += len(block["tick"])
    result = tally.result()
    return SessionMechanicsPublic(
        session_id=row.id,
        work_j=float(result["work_j"] or 0.0),
        mean_power_w=result["mean_power_w"],
        active_s=float(result["active_s"] or 0.0),
        n_samples=n_samples,
    )
