"""A subject's care team: read it (admins and therapists), add and remove therapists (admins
and members of the team). Every change is audited; a refused change too."""

from __future__ import annotations

import sqlalchemy as sa
from fastapi import APIRouter
from sqlalchemy.orm import Session, aliased

from backend.api.deps import ClinicalUser, IdPath, SessionDep
from backend.api.routes.subjects import get_subject
from backend.audit import record_audit
from backend.care_team import access_of, add_member, require_care_team
from backend.errors import Conflict, NotFound
from backend.models import CareTeamMember, Subject, User
from backend.schemas.care_team import CareTeamMemberPublic, CareTeamPublic, CareTeamUser

router = APIRouter(prefix="/subjects", tags=["care team"])


def care_team_public(db: Session, *, subject: Subject, viewer: User) -> CareTeamPublic:
    """The team as ``viewer`` sees it; candidates only for those who may manage it."""
    adder = aliased(User)
    rows = db.execute(
        sa.select(CareTeamMember, User, adder.username)
        .join(User, User.id == CareTeamMember.user_id)
        .outerjoin(adder, adder.id == CareTeamMember.added_by_id)
        .where(CareTeamMember.subject_id == subject.id)
        .order_by(User.username)
    ).all()
    members = [
        CareTeamMemberPublic(user_id=user.id, username=user.username,
                             display_name=user.display_name, added_at=member.added_at,
                             added_by=added_by)
        for member, user, added_by in rows
    ]  # fmt: skip
    can_manage = access_of(db, user=viewer, subject_id=subject.id) == "full"
    candidates: list[CareTeamUser] = []
    if can_manage:
        on_team = {member.user_id for member in members}
        candidates = [
            CareTeamUser(user_id=user.id, username=user.username, display_name=user.display_name)
            for user in db.scalars(
                sa.select(User)
                .where(User.role == "therapist", User.active.is_(True))
                .order_by(User.username)
            )
            if user.id not in on_team
        ]
    return CareTeamPublic(
        subject_id=subject.id, members=members, can_manage=can_manage, candidates=candidates
    )


@router.get("/{subject_id}/care-team", response_model=CareTeamPublic)
def read_care_team(subject_id: IdPath, user: ClinicalUser, db: SessionDep) -> CareTeamPublic:
    """Who is on the subject's care team, and whether the caller may change it."""
    subject = get_subject(db=db, subject_id=subject_id)
    team = care_team_public(db, subject=subject, viewer=user)
    members = [member.user_id for member in team.members]
    record_audit(db, actor=user, action="care_team.read", object_type="subject",
                 object_id=subject.id, detail={"members": members})  # fmt: skip
    db.commit()
    return team


@router.put("/{subject_id}/care-team/{user_id}", response_model=CareTeamPublic)
def add_care_team_member(
    subject_id: IdPath, user_id: IdPath, user: ClinicalUser, db: SessionDep
) -> CareTeamPublic:
    """Put an active therapist on the team (admins and members; adding a member is a no-op)."""
    subject = get_subject(db=db, subject_id=subject_id)
    require_care_team(db, user=user, subject=subject, action="care_team.add",
                      doing="change the care team of")  # fmt: skip
    if subject.erased_at is not None:
        raise Conflict(f"subject {subject.id} was erased: it has no care team any more")
    member = db.get(User, user_id)
    if member is None:
        raise NotFound(f"no user {user_id}")
    if member.role != "therapist" or not member.active:
        # The request is well formed; the user's role or state is what stands in the way.
        raise Conflict(
            f"user_id: {member.username} is not an active therapist (admins see every subject)"
        )
    if add_member(db, subject_id=subject.id, user_id=member.id, added_by=user):
        record_audit(db, actor=user, action="care_team.add", object_type="subject",
                     object_id=subject.id, detail={"user_id": member.id})  # fmt: skip
    db.commit()
    return care_team_public(db, subject=subject, viewer=user)


@router.delete("/{subject_id}/care-team/{user_id}", response_model=CareTeamPublic)
def remove_care_team_member(
    subject_id: IdPath, user_id: IdPath, user: ClinicalUser, db: SessionDep
) -> CareTeamPublic:
    """Take a therapist off the team (admins and members; a member may leave)."""
    subject = get_subject(db=db, subject_id=subject_id)
    require_care_team(db, user=user, subject=subject, action="care_team.remove",
                      doing="change the care team of")  # fmt: skip
    member = db.get(CareTeamMember, (subject.id, user_id))
    if member is None:
        raise NotFound(f"user {user_id} is not on the care team of subject {subject.code}")
    db.delete(member)
    record_audit(db, actor=user, action="care_team.remove", object_type="subject",
                 object_id=subject.id, detail={"user_id": user_id})  # fmt: skip
    db.commit()
    return care_team_public(db, subject=subject, viewer=user)
