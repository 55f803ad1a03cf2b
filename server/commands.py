"""Server commands: ``exotune serve``, ``exotune db upgrade|current``, ``exotune user create``."""

from __future__ import annotations

import argparse
import getpass
import os
import sys
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

#: Adds to the app before it serves (the composition root passes the dashboard's mount).
AppExtension = Callable[[Any, Any], object]


def register(sub: argparse._SubParsersAction,  # type: ignore[type-arg]
             extend_app: AppExtension | None = None) -> None:
    p = sub.add_parser("serve", help="start the API and the dashboard (embedded SQLite by "
                                     "default)")
    p.add_argument("--host", default=None, help="bind address (default EXOTUNE_HOST or "
                                                "127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default EXOTUNE_PORT or 8000)")
    p.set_defaults(handler=cmd_serve, extend_app=extend_app)

    db = sub.add_parser("db", help="database migrations")
    dbs = db.add_subparsers(dest="db_command", required=True, metavar="COMMAND")
    dbs.add_parser("upgrade", help="migrate the database to the latest revision").set_defaults(
        handler=cmd_db_upgrade)
    dbs.add_parser("current", help="print the database's revision").set_defaults(
        handler=cmd_db_current)

    user = sub.add_parser("user", help="manage accounts")
    us = user.add_subparsers(dest="user_command", required=True, metavar="COMMAND")
    c = us.add_parser("create", help="create an account")
    c.add_argument("--email", required=True)
    c.add_argument("--role", required=True, choices=["admin", "clinician", "viewer"])
    c.add_argument("--name", default="")
    c.add_argument("--team", default=None, help="care team name to add the user to "
                                                "(created if missing)")
    c.add_argument("--password-env", default=None, metavar="VAR",
                   help="read the password from this environment variable (else prompt)")
    c.set_defaults(handler=cmd_user_create)


def _settings(args: argparse.Namespace):  # noqa: ANN202
    from server.core.config import Settings

    overrides = {}
    if getattr(args, "host", None):
        overrides["host"] = args.host
    if getattr(args, "port", None):
        overrides["port"] = args.port
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        raise ValueError("; ".join(e["msg"].removeprefix("Value error, ")
                                   for e in exc.errors())) from None


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app
    from server.bootstrap import bootstrap
    from server.core.migrate import is_current

    settings = _settings(args)
    app = create_app(settings)
    if not is_current(app.state.engine):
        print("error: the database is not at the latest migration; run `exotune db upgrade`",
              file=sys.stderr)
        return 2
    extend = getattr(args, "extend_app", None)
    if extend is not None:
        extend(app, settings)
    boot = bootstrap(app.state.sessions, settings)
    url = f"http://{settings.host}:{settings.port}"
    if extend is not None:
        print(f"exotune on {url}/  (open it and log in; API docs: {url}/docs; database: "
              f"{_safe(settings.url)})")
    else:
        print(f"exotune API on {url}  (docs: {url}/docs; database: {_safe(settings.url)})")
    if boot.admin_email:
        print(f"created admin account {boot.admin_email}")
        if boot.generated_password:
            print(f"one-time password (shown only now): {boot.generated_password}")
    if boot.demo_patient_id:
        print(f"created demo patient {boot.demo_patient_id} with the paper's profile")
    sys.stdout.flush()
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info")
    return 0


def _safe(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from server.core.db import make_engine
    from server.core.migrate import current, upgrade

    settings = _settings(args)
    engine = make_engine(settings.url)
    before = current(engine)
    upgrade(engine)
    print(f"database {_safe(settings.url)}: {before or 'empty'} -> {current(engine)}")
    return 0


def cmd_db_current(args: argparse.Namespace) -> int:
    from server.core.db import make_engine
    from server.core.migrate import current, head

    settings = _settings(args)
    rev = current(make_engine(settings.url))
    print(f"{rev or 'empty'} (latest: {head()})")
    return 0


def cmd_user_create(args: argparse.Namespace) -> int:
    from fastapi import HTTPException
    from sqlalchemy import select

    from server.core.db import make_engine, make_sessionmaker
    from server.core.migrate import upgrade
    from server.users import service
    from server.users.models import CareTeam
    from server.users.schemas import UserCreate

    settings = _settings(args)
    if args.password_env:
        password = os.environ.get(args.password_env)
        if not password:
            raise ValueError(f"environment variable {args.password_env} is empty or unset")
    else:
        password = getpass.getpass("password: ")
        if password != getpass.getpass("again: "):
            raise ValueError("the passwords differ")
    try:
        data = UserCreate(email=args.email, full_name=args.name, role=args.role,
                          password=password)
    except ValidationError as exc:
        raise ValueError("; ".join(f"{e['loc'][0]}: {e['msg']}" for e in exc.errors())) from None
    engine = make_engine(settings.url)
    if settings.embedded:
        upgrade(engine)
    with make_sessionmaker(engine)() as db:
        try:
            user = service.create_user(db, data, actor=None)
        except HTTPException as exc:
            raise ValueError(str(exc.detail)) from None
        if args.team:
            team = db.scalar(select(CareTeam).where(CareTeam.name == args.team))
            if team is None:
                team = service.create_team(db, args.team, actor=None)
            service.add_member(db, team, user, actor=None)
        db.commit()
        print(f"created {user.role} {user.email} (id {user.id})")
    return 0
