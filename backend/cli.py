"""Backend commands of ``helrr``: ``serve``, ``db upgrade|current``, ``user create``,
``robot register``, ``up``.

Settings come from the environment (``DATABASE_URL``, ``HELRR_DATA_DIR`` …). Commands that
touch the data refuse a database that is not at the code's migration head and say to run
``helrr db upgrade``. Generated passwords and robot tokens are printed once, on stdout.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from controller.robot.cli import add_robot_commands

logger = logging.getLogger(__name__)

#: backend.models.ROLES, spelled out so that `helrr --help` does not import SQLAlchemy.
ROLE_CHOICES = ("admin", "therapist", "researcher")


def add_commands(subparsers: Any) -> None:
    """Register the backend's subcommands on the ``helrr`` parser's subparsers."""
    serve = subparsers.add_parser("serve", help="run the backend web server (uvicorn)")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    serve.add_argument(
        "--forwarded-allow-ips",
        default="",
        metavar="IPS",
        help="comma-separated addresses or networks of the reverse proxies whose "
        "X-Forwarded-For/-Proto headers are trusted (default: none, not even 127.0.0.1)",
    )
    serve.add_argument(
        "--link-port",
        type=int,
        default=None,
        help="TCP port of the robot link, served by link worker processes apart from the API "
        "(default: --port + 1); controllers dial http://HOST:LINK_PORT",
    )
    serve.add_argument(
        "--link-workers",
        type=int,
        default=1,
        help="link worker processes (default 1; 0 serves the robot link in the API process, "
        "where API load delays it)",
    )
    serve.set_defaults(handler=_serve)

    db = subparsers.add_parser("db", help="database migrations")
    db_commands = db.add_subparsers(dest="db_command", metavar="DB_COMMAND", required=True)
    upgrade = db_commands.add_parser("upgrade", help="apply the migrations")
    upgrade.add_argument("--revision", default="head", help="target revision (default head)")
    upgrade.set_defaults(handler=_db_upgrade)
    current = db_commands.add_parser("current", help="show the database's revision")
    current.set_defaults(handler=_db_current)

    user = subparsers.add_parser("user", help="staff accounts")
    user_commands = user.add_subparsers(dest="user_command", metavar="USER_COMMAND", required=True)
    create = user_commands.add_parser(
        "create", help="create a user (prints a generated password once unless one is given)"
    )
    create.add_argument("--username", required=True)
    create.add_argument("--role", required=True, choices=ROLE_CHOICES)
    create.add_argument("--display-name", default="")
    create.add_argument(
        "--password-stdin", action="store_true", help="read the password from the first stdin line"
    )
    create.set_defaults(handler=_user_create)

    up = subparsers.add_parser(
        "up",
        help="run everything on this machine: backend on SQLite, a simulated robot, the web UI",
        description="Upgrade the SQLite database in --data-dir, create a demo admin on the first "
        "run (its password is printed once), register the simulated robot 'sim-1', build the web "
        "UI when needed (npm), then run the backend and one simulated controller with its 3-D "
        "view until Ctrl-C.",
    )
    up.add_argument("--port", type=int, default=8000, help="the backend's TCP port (default 8000)")
    up.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    up.add_argument(
        "--data-dir", type=Path, default=Path("data"), help="database, tokens, journal (./data)"
    )
    up.add_argument(
        "--view-port", type=int, default=8080, help="the 3-D view's port on 127.0.0.1 (8080)"
    )
    up.add_argument("--no-build", action="store_true", help="do not build the web UI")
    up.add_argument("--no-controller", action="store_true", help="run the backend alone")
    up.set_defaults(handler=_up)

    robot = subparsers.add_parser("robot", help="robot registrations and fieldbus tools")
    robot_commands = robot.add_subparsers(
        dest="robot_command", metavar="ROBOT_COMMAND", required=True
    )
    register = robot_commands.add_parser("register", help="register a robot; prints its token once")
    register.add_argument("name")
    register.set_defaults(handler=_robot_register)
    add_robot_commands(robot_commands)  # drive-sim: controller/robot/cli.py


def _quiet_alembic(args: argparse.Namespace) -> None:
    # Alembic logs every plugin it loads at INFO; only -v should show that.
    if not getattr(args, "verbose", False):
        logging.getLogger("alembic").setLevel(logging.WARNING)


def _fail(message: str) -> int:
    print(f"helrr: error: {message}", file=sys.stderr)
    return 1


def _serve(args: argparse.Namespace) -> int:
    import uvicorn  # noqa: PLC0415 - keeps `helrr --help` fast

    from backend.app import create_app  # noqa: PLC0415
    from backend.db import DatabaseError, check_migrations_current, make_engine  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    _quiet_alembic(args)
    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        check_migrations_current(engine)
    except DatabaseError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()
    if args.link_workers < 0:
        return _fail(f"--link-workers must be 0 or more, got {args.link_workers}")
    options = uvicorn_options(args)
    if args.link_workers == 0:
        uvicorn.run(create_app(settings), **options)
        return 0
    return _serve_with_link_workers(args, settings, options)


def _serve_with_link_workers(args: argparse.Namespace, settings: Any, options: Any) -> int:
    import os  # noqa: PLC0415
    import tempfile  # noqa: PLC0415

    import uvicorn  # noqa: PLC0415

    from backend.app import create_app  # noqa: PLC0415
    from backend.link.supervisor import LinkSupervisor, bind_link_socket  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    link_port = args.link_port if args.link_port is not None else args.port + 1
    if link_port == args.port:
        return _fail(f"--link-port must differ from --port ({args.port})")
    try:
        sock = bind_link_socket(args.host, link_port)
    except OSError as exc:
        return _fail(f"cannot listen on the link port {args.host}:{link_port}: {exc.strerror}")
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="helrr-link-") as private:
        if not settings.redis_url:
            # The workers talk to this process on a socket in a directory only we can enter.
            ipc = os.path.join(private, "link.sock")
            env["HELRR_LINK_IPC_SOCKET"] = ipc
            settings = Settings(link_ipc_socket=ipc)
        app = create_app(settings)
        supervisor = LinkSupervisor(sock, workers=args.link_workers, env=env)
        app.state.link_supervisor = supervisor
        supervisor.start()
        print(f"robot link on {args.host}:{link_port} ({args.link_workers} link worker(s))",
              file=sys.stderr, flush=True)  # fmt: skip
        try:
            uvicorn.run(app, **options)
        finally:
            supervisor.stop()
    return 0


def uvicorn_options(args: argparse.Namespace) -> dict[str, Any]:
    """uvicorn's options for ``helrr serve``.

    Forwarded headers are honoured only from the proxies given in ``--forwarded-allow-ips``:
    uvicorn's own default trusts 127.0.0.1 (and reads ``FORWARDED_ALLOW_IPS`` from the
    environment), so any local process could claim to be any client and dodge the
    per-address sign-in throttle. The option is therefore always passed explicitly.
    """
    proxies = ",".join(part.strip() for part in args.forwarded_allow_ips.split(",") if part.strip())
    return {
        "host": args.host,
        "port": args.port,
        "proxy_headers": bool(proxies),
        "forwarded_allow_ips": proxies,
    }


def _db_upgrade(args: argparse.Namespace) -> int:
    from backend.db import current_revision, make_engine, upgrade_database  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    _quiet_alembic(args)
    settings = Settings()
    upgrade_database(settings.database_url, args.revision)
    engine = make_engine(settings.database_url)
    try:
        print(f"database is at revision {current_revision(engine)}")
    finally:
        engine.dispose()
    return 0


def _db_current(args: argparse.Namespace) -> int:
    from backend.db import current_revision, head_revision, make_engine  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    _quiet_alembic(args)
    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        current = current_revision(engine)
    finally:
        engine.dispose()
    head = head_revision()
    state = "up to date" if current == head else "behind: run `helrr db upgrade`"
    print(f"database is at revision {current or 'none (empty)'}; code expects {head} ({state})")
    return 0 if current == head else 1


def _read_password_line() -> str:
    line = sys.stdin.readline()
    password = line[:-1] if line.endswith("\n") else line
    if not password:
        raise ValueError("--password-stdin: no password on stdin")
    return password


def _user_create(args: argparse.Namespace) -> int:
    from backend.api.routes.users import create_user  # noqa: PLC0415
    from backend.audit import SYSTEM_ACTOR, record_audit  # noqa: PLC0415
    from backend.db import (  # noqa: PLC0415
        DatabaseError,
        check_migrations_current,
        make_engine,
        make_session_factory,
    )
    from backend.errors import ApiError  # noqa: PLC0415
    from backend.schemas.users import UserCreate  # noqa: PLC0415
    from backend.security import make_password_hasher  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    password = _read_password_line() if args.password_stdin else None
    body = UserCreate(
        username=args.username, role=args.role, display_name=args.display_name, password=password
    )
    _quiet_alembic(args)
    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        check_migrations_current(engine)
        with make_session_factory(engine)() as db:
            try:
                user, generated = create_user(
                    db=db,
                    hasher=make_password_hasher(settings),
                    username=body.username,
                    role=body.role,
                    display_name=body.display_name,
                    password=body.password,
                )
            except ApiError as exc:
                raise ValueError(exc.detail) from exc
            record_audit(
                db,
                actor=SYSTEM_ACTOR,
                action="user.create",
                object_type="user",
                object_id=user.id,
                detail={"role": user.role, "via": "cli"},
            )
            db.commit()
    except DatabaseError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()
    print(f"created {user.role} {user.username!r} (id {user.id})")
    if generated is not None:
        print(f"password (shown once): {generated}")
    return 0


def _robot_register(args: argparse.Namespace) -> int:
    from backend.api.routes.robots import register_robot  # noqa: PLC0415
    from backend.audit import SYSTEM_ACTOR, record_audit  # noqa: PLC0415
    from backend.db import (  # noqa: PLC0415
        DatabaseError,
        check_migrations_current,
        make_engine,
        make_session_factory,
    )
    from backend.errors import ApiError  # noqa: PLC0415
    from backend.schemas.robots import RobotCreate  # noqa: PLC0415
    from backend.settings import Settings  # noqa: PLC0415

    body = RobotCreate(name=args.name)
    _quiet_alembic(args)
    settings = Settings()
    engine = make_engine(settings.database_url)
    try:
        check_migrations_current(engine)
        with make_session_factory(engine)() as db:
            try:
                robot, token = register_robot(db=db, name=body.name)
            except ApiError as exc:
                raise ValueError(exc.detail) from exc
            record_audit(
                db,
                actor=SYSTEM_ACTOR,
                action="robot.create",
                object_type="robot",
                object_id=robot.id,
                detail={"via": "cli"},
            )
            db.commit()
    except DatabaseError as exc:
        return _fail(str(exc))
    finally:
        engine.dispose()
    print(f"registered robot {robot.name!r} (id {robot.id})")
    print(f"robot token (shown once): {token}")
    return 0


def _up(args: argparse.Namespace) -> int:
    _quiet_alembic(args)
    from backend.up import UpOptions, run  # noqa: PLC0415

    return run(
        UpOptions(
            port=args.port,
            host=args.host,
            data_dir=args.data_dir,
            view_port=args.view_port,
            build_frontend=not args.no_build,
            controller=not args.no_controller,
        )
    )
