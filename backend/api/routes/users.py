"""Staff accounts, managed by admins: create, read, list, change role or display name,
deactivate, reset the password, unlock (lift sign-in delays), delete.

A user who has run training sessions cannot be deleted (their records name them): deactivate
instead. The last active admin cannot be demoted, deactivated or deleted, and no admin can do
that to their own account (another admin can). Deactivating a user
or resetting their password ends their browser sessions at once (their API tokens stop working
while they are deactivated).
"""

from __future__ import annotations

import logging

import sqlalchemy as sa
from argon2 import PasswordHasher
from fastapi import APIRouter, Query, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.api.deps import (
    AdminUser,
    IdPath,
    LoginThrottleDep,
    Pagination,
    PasswordHasherDep,
    SessionDep,
)
from backend.api.routes.totp import clear_totp
from backend.audit import record_audit
from backend.errors import Conflict, InvalidInput, NotFound
from backend.models import Role, TrainingSession, User
from backend.schemas.users import (
    PasswordReset,
    PasswordResetDone,
    UserCreate,
    UserCreated,
    UserPublic,
    UsersPublic,
    UserUpdate,
)
from backend.security import end_user_sessions, generate_password, hash_password, password_problem

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/users", tags=["users"])


def like_pattern(text: str) -> str:
    """A case-insensitive LIKE pattern matching ``text`` anywhere (wildcards escaped with \\)."""
    escaped = text.lower().replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
    return f"%{escaped}%"


def get_user(*, db: Session, user_id: int) -> User:
    """The user with ``user_id``, or NotFound."""
    user = db.get(User, user_id)
    if user is None:
        raise NotFound(f"no user {user_id}")
    return user


def create_user(
    *,
    db: Session,
    hasher: PasswordHasher,
    username: str,
    role: Role,
    display_name: str = "",
    password: str | None = None,
) -> tuple[User, str | None]:
    """Add a user (flushed, not committed).

    Returns:
        The user, and the generated password when ``password`` was None (else None).
    Raises:
        Conflict: the username is taken.
        InvalidInput: the password breaks the policy (names ``password``).
    """
    username = username.strip().lower()
    if db.scalar(select(User.id).where(User.username == username)) is not None:
        raise Conflict(f"username {username!r} is taken")
    generated = None
    if password is None:
        password = generated = generate_password()
    problem = password_problem(password, username=username)
    if problem:
        raise InvalidInput("password", problem)
    user = User(
        username=username,
        display_name=display_name,
        role=role,
        password_hash=hash_password(hasher, password),
    )
    db.add(user)
    db.flush()
    return user, generated


def _other_active_admins(db: Session, user: User) -> int:
    count = db.scalar(
        select(func.count())
        .select_from(User)
        .where(User.role == "admin", User.active.is_(True), User.id != user.id)
    )
    return int(count or 0)


def _guard_self(admin: User, user: User, what: str) -> None:
    # An admin who locks themselves out may leave the clinic without one; another admin can.
    if admin.id == user.id:
        raise Conflict(f"you cannot {what} your own account: ask another admin")


def _guard_last_admin(db: Session, user: User, what: str) -> None:
    if user.role == "admin" and user.active and _other_active_admins(db, user) == 0:
        raise Conflict(f"cannot {what} the last active admin: make another admin first")


@router.get("", response_model=UsersPublic)
def list_users(
    admin: AdminUser,
    db: SessionDep,
    page: Pagination,
    search: str | None = Query(
        default=None, max_length=64, description="part of the username or display name"
    ),
) -> UsersPublic:
    """Users, by id; ``search`` matches username or display name, case-insensitively."""
    query = select(User)
    if search:
        pattern = like_pattern(search)
        query = query.where(
            sa.or_(
                func.lower(User.username).like(pattern, escape="\\"),
                func.lower(User.display_name).like(pattern, escape="\\"),
            )
        )
    count = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(query.order_by(User.id).limit(page.limit).offset(page.offset)).all()
    return UsersPublic(items=[UserPublic.model_validate(row) for row in rows], count=count)


@router.post("", response_model=UserCreated, status_code=status.HTTP_201_CREATED)
def create_user_route(
    body: UserCreate, admin: AdminUser, db: SessionDep, hasher: PasswordHasherDep
) -> UserCreated:
    """Create a user. Without ``password`` a strong one is generated and returned once."""
    user, generated = create_user(
        db=db,
        hasher=hasher,
        username=body.username,
        role=body.role,
        display_name=body.display_name,
        password=body.password,
    )
    record_audit(
        db,
        actor=admin,
        action="user.create",
        object_type="user",
        object_id=user.id,
        detail={"role": user.role},
    )
    db.commit()
    return UserCreated(**UserPublic.model_validate(user).model_dump(), password=generated)


@router.get("/{user_id}", response_model=UserPublic)
def read_user(user_id: IdPath, admin: AdminUser, db: SessionDep) -> User:
    return get_user(db=db, user_id=user_id)


@router.patch("/{user_id}", response_model=UserPublic)
def update_user(user_id: IdPath, body: UserUpdate, admin: AdminUser, db: SessionDep) -> User:
    """Change display name, role or active state; deactivation ends the user's sessions."""
    user = get_user(db=db, user_id=user_id)
    changes = body.model_dump(exclude_unset=True)
    if changes.get("role") is None:
        changes.pop("role", None)
    if changes.get("active") is None:
        changes.pop("active", None)
    if changes.get("display_name") is None:
        changes.pop("display_name", None)
    if "role" in changes and changes["role"] != "admin":
        _guard_self(admin, user, "demote")
        _guard_last_admin(db, user, "demote")
    if changes.get("active") is False:
        _guard_self(admin, user, "deactivate")
        _guard_last_admin(db, user, "deactivate")
    changed = sorted(key for key, value in changes.items() if getattr(user, key) != value)
    for key in changed:
        setattr(user, key, changes[key])
    if changes.get("active") is False:
        end_user_sessions(db, user_id=user.id)
    if changed:
        detail: dict[str, object] = {"fields": changed}
        if "role" in changed:
            detail["role"] = user.role
        record_audit(
            db,
            actor=admin,
            action="user.update",
            object_type="user",
            object_id=user.id,
            detail=detail,
        )
    db.commit()
    return user


@router.post("/{user_id}/password", response_model=PasswordResetDone)
def reset_password(
    *,
    user_id: IdPath,
    body: PasswordReset,
    admin: AdminUser,
    db: SessionDep,
    hasher: PasswordHasherDep,
    throttle: LoginThrottleDep,
) -> PasswordResetDone:
    """Set a new password (generated and returned once when none is given); clears a lockout
    and ends the user's browser sessions."""
    user = get_user(db=db, user_id=user_id)
    generated = None
    password = body.password
    if password is None:
        password = generated = generate_password()
    problem = password_problem(password, username=user.username)
    if problem:
        raise InvalidInput("password", problem)
    user.password_hash = hash_password(hasher, password)
    user.failed_logins = 0
    user.locked_until = None
    throttle.unlock(f"user:{user.username}")
    end_user_sessions(db, user_id=user.id)
    record_audit(
        db, actor=admin, action="user.password_reset", object_type="user", object_id=user.id
    )
    db.commit()
    return PasswordResetDone(password=generated)


@router.post("/{user_id}/unlock", response_model=UserPublic)
def unlock_user(
    user_id: IdPath, admin: AdminUser, db: SessionDep, throttle: LoginThrottleDep
) -> User:
    """Lift the sign-in delays of an account (its failed sign-ins are forgotten, in this
    process and on the row); audited. The password and sessions stay as they are."""
    user = get_user(db=db, user_id=user_id)
    throttle.unlock(f"user:{user.username}")
    detail = {
        "failed_logins": user.failed_logins,
        "was_delayed": user.locked_until is not None,
    }
    user.failed_logins = 0
    user.locked_until = None
    record_audit(
        db, actor=admin, action="user.unlock", object_type="user", object_id=user.id, detail=detail
    )
    db.commit()
    return user


@router.delete("/{user_id}/totp", status_code=status.HTTP_204_NO_CONTENT)
def remove_totp(user_id: IdPath, admin: AdminUser, db: SessionDep) -> None:
    """Take another user's second factor off (they lost their phone); they enrol again."""
    user = get_user(db=db, user_id=user_id)
    _guard_self(admin, user, "remove the second factor of")
    if user.totp_secret is None and not user.totp_enabled:
        return
    clear_totp(user)
    end_user_sessions(db, user_id=user.id)
    record_audit(db, actor=admin, action="user.totp_remove", object_type="user", object_id=user.id)
    db.commit()


@router.delete("/{user_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_user(user_id: IdPath, admin: AdminUser, db: SessionDep) -> None:
    """Delete a user who never ran a session (else 409: deactivate them instead)."""
    user = get_user(db=db, user_id=user_id)
    _guard_self(admin, user, "delete")
    _guard_last_admin(db, user, "delete")
    sessions = db.scalar(
        select(func.count())
        .select_from(TrainingSession)
        .where(TrainingSession.therapist_id == user.id)
    )
    if sessions:
        raise Conflict(
            f"user {user_id} ran {sessions} training session(s), which keep naming them: "
            "deactivate the account instead"
        )
    record_audit(
        db,
        actor=admin,
        action="user.delete",
        object_type="user",
        object_id=user.id,
        detail={"username": user.username},
    )
    db.delete(user)
    db.commit()
