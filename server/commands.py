"""Server commands: ``exotune serve``, ``exotune db ...``, ``exotune user create``."""

from __future__ import annotations

import argparse
import contextlib
import getpass
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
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

    db = sub.add_parser("db", help="the database: migrations, wait, backup, restore")
    dbs = db.add_subparsers(dest="db_command", required=True, metavar="COMMAND")
    dbs.add_parser("upgrade", help="migrate the database to the latest revision").set_defaults(
        handler=cmd_db_upgrade)
    dbs.add_parser("current", help="print the database's revision").set_defaults(
        handler=cmd_db_current)
    w = dbs.add_parser("wait", help="wait until the database accepts connections (retries with "
                                    "backoff; exit code 1 after the timeout)")
    w.add_argument("--timeout", type=float, default=DEFAULT_WAIT_S, metavar="S",
                   help=f"give up after S seconds (default {DEFAULT_WAIT_S:g})")
    w.set_defaults(handler=cmd_db_wait)
    b = dbs.add_parser("backup", help="copy the embedded SQLite database to PATH, consistently, "
                                      "while the server runs (PostgreSQL: use pg_dump)")
    b.add_argument("path", type=Path, metavar="PATH")
    b.add_argument("--force", action="store_true", help="replace PATH if it exists")
    b.set_defaults(handler=cmd_db_backup)
    r = dbs.add_parser("restore", help="replace the embedded SQLite database with the checked "
                                       "backup PATH (stop the server first; the old file is "
                                       "kept beside it)")
    r.add_argument("path", type=Path, metavar="PATH")
    r.set_defaults(handler=cmd_db_restore)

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
    settings = _settings(args)
    # Before the app opens the database (the embedded one migrates itself): a restore in
    # progress refuses this start, and a restore refuses while this server runs.
    with _serving_lock(settings.url):
        return _serve(args, settings)


def _serving_lock(url: str) -> contextlib.AbstractContextManager[None]:
    from server.core.backup import BackupError, serving, sqlite_path

    try:
        return serving(sqlite_path(url))
    except BackupError:  # not an SQLite file: nothing this command restores
        return contextlib.nullcontext()


def _serve(args: argparse.Namespace, settings: Any) -> int:
    import uvicorn

    from server.app import create_app
    from server.bootstrap import bootstrap
    from server.core.migrate import is_current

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
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info",
                ws_per_message_deflate=settings.ws_deflate)
    return 0


def _safe(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    from server.core.db import make_engine
    from server.core.migrate import current, upgrade

    settings = _settings(args)
    engine = make_engine(settings.url)
    try:
        before = current(engine)
        upgrade(engine)
        print(f"database {_safe(settings.url)}: {before or 'empty'} -> {current(engine)}")
    finally:  # no pooled connection left open (a restore in this process would see it)
        engine.dispose()
    return 0


#: `exotune db wait`'s default patience, and its backoff between attempts.
DEFAULT_WAIT_S = 60.0
FIRST_DELAY_S = 0.25
MAX_DELAY_S = 2.0
#: Connection errors that waiting does not cure: report them at once.
FATAL = re.compile(r"password authentication failed|no pg_hba\.conf entry|"
                   r"database \"[^\"]*\" does not exist|role \"[^\"]*\" does not exist")


class DatabaseUnavailable(ValueError):
    """The database did not accept a connection in time (the message names its host only)."""


def _where(url: Any) -> str:
    if url.get_backend_name() == "sqlite":
        return f"the SQLite database {url.database}"
    return f"the database at {url.host or 'localhost'}:{url.port or 5432}"


def _reason(exc: BaseException, password: str | None) -> str:
    orig = getattr(exc, "orig", None) or exc
    text = " ".join(str(orig).split()) or type(orig).__name__
    if password:
        text = text.replace(password, "***")
    return text[:300]


def wait_for_database(url: str, timeout: float,
                      report: Callable[[str], None] = lambda _: None) -> int:
    """Connect to ``url`` until it answers ``SELECT 1`` or ``timeout`` seconds have passed,
    backing off from 0.25 s to 2 s between tries; returns the number of attempts. Raises
    DatabaseUnavailable naming the host (never the password)."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError
    from sqlalchemy.pool import NullPool

    try:
        u = make_url(url)
    except ArgumentError:  # its message would quote the URL, password and all
        raise DatabaseUnavailable("EXOTUNE_DATABASE_URL is not a valid database URL") from None
    where = _where(u)
    deadline = time.monotonic() + timeout
    delay, attempts, last = FIRST_DELAY_S, 0, ""
    while True:
        attempts += 1
        connect_args: dict[str, Any] = {}
        if u.get_backend_name() == "postgresql":
            # libpq's own bound on one attempt, in whole seconds (it takes 2 at least), so a
            # host that drops packets cannot stretch the wait past the timeout by more.
            left = max(2, min(5, int(deadline - time.monotonic() + 0.999)))
            connect_args["connect_timeout"] = left
        engine = create_engine(u, poolclass=NullPool, connect_args=connect_args)
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            return attempts
        except Exception as exc:  # any driver's failure to connect is a reason to wait
            reason = _reason(exc, u.password)
            if FATAL.search(reason):
                raise DatabaseUnavailable(f"{where} refused the connection: {reason}") from None
            if reason != last:
                report(f"waiting for {where}: {reason}")
                last = reason
        finally:
            engine.dispose()
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise DatabaseUnavailable(
                f"{where} did not accept a connection within {timeout:g} s ({attempts} "
                f"attempt{'s' if attempts > 1 else ''}); last error: {last}")
        time.sleep(min(delay, remaining))  # the last try comes at the deadline
        delay = min(delay * 2, MAX_DELAY_S)


def cmd_db_wait(args: argparse.Namespace) -> int:
    from sqlalchemy.engine import make_url

    settings = _settings(args)
    start = time.monotonic()
    try:
        attempts = wait_for_database(settings.url, args.timeout,
                                     report=lambda m: print(m, file=sys.stderr, flush=True))
    except DatabaseUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"{_where(make_url(settings.url))} accepts connections ({attempts} attempt"
          f"{'s' if attempts > 1 else ''}, {time.monotonic() - start:.1f} s)")
    return 0


def cmd_db_backup(args: argparse.Namespace) -> int:
    from server.core.backup import backup, sqlite_path

    settings = _settings(args)
    result = backup(sqlite_path(settings.url), args.path, overwrite=args.force)
    print(f"backed up {sqlite_path(settings.url)} to {result.path} ({result.size:,} bytes, "
          f"revision {result.revision or 'none'})")
    return 0


def cmd_db_restore(args: argparse.Namespace) -> int:
    from server.core.backup import restore, sqlite_path
    from server.core.migrate import head

    settings = _settings(args)
    db = sqlite_path(settings.url)
    result = restore(args.path, db)
    print(f"restored {db} from {args.path} (revision {result.revision})")
    if result.kept is not None:
        print(f"the database it replaced is kept as {result.kept}")
    if result.revision != head():
        print(f"it is at an older revision than this exotune's ({head()}): `exotune serve` "
              "migrates the embedded database when it starts (or run `exotune db upgrade`)")
    return 0


def cmd_db_current(args: argparse.Namespace) -> int:
    from server.core.db import make_engine
    from server.core.migrate import current, head

    settings = _settings(args)
    engine = make_engine(settings.url)
    try:
        rev = current(engine)
    finally:
        engine.dispose()
    print(f"{rev or 'empty'} (latest: {head()})")
    return 0


def cmd_user_create(args: argparse.Namespace) -> int:
    from server.core.db import make_engine, make_sessionmaker
    from server.core.migrate import upgrade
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
    with contextlib.ExitStack() as cleanup:
        cleanup.callback(engine.dispose)
        if settings.embedded:
            upgrade(engine)
        return _create_user(make_sessionmaker(engine), data, args.team)


def _create_user(sessions: Any, data: Any, team_name: str | None) -> int:
    from fastapi import HTTPException
    from sqlalchemy import select

    from server.users import service
    from server.users.models import CareTeam

    with sessions() as db:
        try:
            user = service.create_user(db, data, actor=None)
        except HTTPException as exc:
            raise ValueError(str(exc.detail)) from None
        if team_name:
            team = db.scalar(select(CareTeam).where(CareTeam.name == team_name))
            if team is None:
                team = service.create_team(db, team_name, actor=None)
            service.add_member(db, team, user, actor=None)
        db.commit()
        print(f"created {user.role} {user.email} (id {user.id})")
    return 0
