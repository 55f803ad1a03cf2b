"""Schemathesis over the whole OpenAPI spec of the server, with every check it has.

In process (ASGI, no network), three runs:

* every operation as an admin (bearer token on every call), with path ids and body ids often
  mapped onto rows that exist, and schema-valid profiles and controller files often replaced by
  ones that pass the cross-field checks, so the code behind authentication, validation and the
  404s runs too (the last test asserts that every operation answered 2xx at least once); after
  every refused request (4xx; login aside, a failed login is audited by design) the database
  must be exactly as it was. Session ids map onto a running and an e-stopped live session
  (started afresh for each session operation: schemathesis ends the app's lifespan, which
  stops every session, after each one), a stopped one with seconds recorded and an
  interrupted one with none; experiment ids onto a finished job with its figure and a failed
  one. What requests set going in the background (a session's events and status, a
  calibration's end) is waited for before the database is compared (settle);
* every operation without a token, and again with a forged one: everything but ``/healthz``,
  ``/readyz`` and the login answers 401 (405 to a method the path does not have, 404 to a path
  no route has), as the spec documents, and changes nothing;
* a stateful run along the links schemathesis infers (create a patient, then read, patch, save
  a version...), each sequence on a freshly restored database.

All built-in checks are on in every phase (examples, coverage, fuzzing, stateful):
``not_a_server_error``, ``status_code_conformance``, ``content_type_conformance``,
``response_headers_conformance``, ``response_schema_conformance``, ``negative_data_rejection``,
``positive_data_acceptance``, ``use_after_free``, ``ensure_resource_availability``,
``missing_required_header``, ``ignored_auth``, ``object_level_authorization``,
``unsupported_method``, ``allow_header_conformance``. The one adjustment, per operation, is
SEMANTIC_422 below.
"""

from __future__ import annotations

import os
import re
import sqlite3
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from contextlib import closing
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import schemathesis
from fastapi import FastAPI
from hypothesis import strategies as st
from schemathesis.core.parameters import ParameterLocation
from schemathesis.generation.meta import TestPhase
from seed_server import Seeded, db_fingerprint, seed, server, start_live_sessions
from sqlalchemy import func, select
from sqlalchemy.engine import Engine

from core_fuzzy import formats
from core_fuzzy.presets import f_Ed, f_Eo
from server.core.schemas import MAX_ID
from server.profiles.models import ProfileVersion
from sim_device.settings import DeviceSettings, TuningProfile

#: Bounded and repeatable by default; EXOTUNE_SCHEMATHESIS_SEED=<n> (and _EXAMPLES=<n>) explore
#: further from another seed.
MAX_EXAMPLES = int(os.environ.get("EXOTUNE_SCHEMATHESIS_EXAMPLES", "30"))
SEED = int(os.environ.get("EXOTUNE_SCHEMATHESIS_SEED", "0"))
UNPROTECTED = {"/healthz", "/readyz", "/api/v1/auth/login"}

# Why 422 is a documented answer to schema-valid data on some operations: what JSON Schema
# cannot say. A profile's cross-field rules (triangle feet ordered, term and input names
# unique, each controller with two inputs, gain_floor below gain_ceiling, rules naming existing
# terms, the rule-base checks) and the syntax of an imported .fis/.fcl/.fll file; and that a
# team_id, user_id or version in a body names a row that exists (the URL's resource exists, so
# that is a 422 naming the field, not a 404). Data that matches the schema can still be refused
# there with a 422 that says why; positive_data_acceptance keeps running on these operations,
# and only also accepts that documented 422. Likewise a session's or an experiment's start:
# patient_id and profile_version must name rows that exist, an LSL serial a device that
# answers.
ALSO_422 = ["2xx", "3xx", "401", "403", "404", "409", "422", "429", "5xx"]
#: schemathesis's answers that refuse schema-violating data, and the body limit's 413
NEGATIVE_REFUSED = ["400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428",
                    "429", "5xx"]
SEMANTIC_422 = [
    ("POST", r"^/api/v1/patients/\{patient_id\}/profiles(/import)?$"),
    ("POST", r"^/api/v1/patients$"),
    ("POST", r"^/api/v1/care-teams/\{team_id\}/members$"),
    ("PUT", r"^/api/v1/patients/\{patient_id\}/profiles/active$"),
    ("POST", r"^/api/v1/(sessions|experiments)$"),
]
#: GET /devices waits its ``timeout`` (up to 5 s) for LSL answers on every accepted request:
#: fewer generated examples there keep the run bounded (examples and coverage cases remain).
DEVICES_EXAMPLES = 3
#: Session ids are drawn as roles, resolved to the ids of the sessions playing them when the
#: case is made (the live ones are started afresh for every session operation).
SESSION_ROLES = ("running", "estopped", "stopped", "empty")
RECORDINGS = ("/recording.csv", "/recording.edf")


def _config() -> schemathesis.Config:
    every_check = {name: {"enabled": True} for name in (
        "not_a_server_error", "status_code_conformance", "content_type_conformance",
        "response_headers_conformance", "response_schema_conformance",
        "negative_data_rejection", "positive_data_acceptance", "use_after_free",
        "ensure_resource_availability", "missing_required_header", "ignored_auth",
        "object_level_authorization", "unsupported_method", "allow_header_conformance")}
    # Schema-violating data may also be refused with 413: a string past its maxLength (an
    # imported controller file's 1,000,000 characters) can make the body larger than the 2 MiB
    # every request is held to, which is refused before any validation.
    every_check["negative_data_rejection"]["expected-statuses"] = NEGATIVE_REFUSED
    return schemathesis.Config.from_dict({
        "seed": SEED or 20_240_611,
        "generation": {"max-examples": MAX_EXAMPLES, "deterministic": not SEED,
                       "database": "none"},
        "phases": {"examples": {"enabled": True}, "coverage": {"enabled": True},
                   "fuzzing": {"enabled": True}, "stateful": {"enabled": True,
                                                               "max-steps": 20}},
        "checks": every_check,
        "operations": [
            *({"include-method": method, "include-path-regex": path,
               "checks": {"positive_data_acceptance": {"expected-statuses": ALSO_422}}}
              for method, path in SEMANTIC_422),
            {"include-method": "GET", "include-path": "/api/v1/devices",
             "generation": {"max-examples": DEVICES_EXAMPLES}}],
    })


def _latest(seeded: Seeded) -> int:
    with seeded.app.state.sessions() as db:
        return db.scalar(select(func.max(ProfileVersion.version)).where(
            ProfileVersion.patient_id == seeded.patient_id)) or 1


def _is_id(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= MAX_ID


def settle(app: FastAPI, timeout: float = 10.0) -> None:
    """Wait until what earlier requests set going in the background is in the database, so
    that a comparison around one request sees that request's writes only: a running
    calibration (its end is audited), session events queued to the recording writers (an
    e-stop's, a marker's), and the status and audit writes the session manager makes on its
    own thread. (Recording chunks keep coming; the fingerprint leaves them out.)"""
    mgr = app.state.session_manager
    deadline = time.monotonic() + timeout

    def wait(what: str, done: Callable[[], bool]) -> None:
        while not done():
            assert time.monotonic() < deadline, f"{what} did not settle within {timeout} s"
            time.sleep(0.005)

    for live in mgr.all():
        wait(f"session {live.id}'s calibration", lambda live=live: not live.alive or not (
            live.snapshot().calibration or {}).get("running"))
    for live in mgr.all():
        wait(f"session {live.id}'s events", lambda live=live: not live.alive
             or live.recorder.stats.pending_events == 0)
    # The manager's one database thread runs its writes in order; no public call waits for
    # them (shutdown would, by ending every session), so queue a no-op behind them.
    mgr._persist.submit(lambda: None).result(timeout)


def _attach_hooks(schema: schemathesis.BaseSchema, seeded: Seeded) -> None:
    """Often replace valid ids with ones that exist, and schema-valid profiles and controller
    files with ones that also pass the cross-field checks; only in parts generated as valid,
    so negative cases stay negative. What is drawn never depends on the database (Hypothesis
    replays draws); only the base_version put in is read from it, and a session id drawn as
    a role is resolved to the session playing it in this test item."""
    path_pools: dict[str, st.SearchStrategy[int]] = {
        name: st.sampled_from(pool) for name, pool in (
            ("patient_id", (seeded.patient_id,)), ("user_id", seeded.user_ids),
            ("team_id", seeded.team_ids), ("version", seeded.versions),
            ("other", seeded.versions), ("experiment_id", seeded.experiment_ids))}
    # A role missing (no live sessions outside the session operations) maps to a stopped one.
    path_pools["session_id"] = st.sampled_from(SESSION_ROLES).map(
        lambda role: seeded.sessions.get(role, seeded.sessions["stopped"]))

    often = st.integers(0, 3).map(bool)  # three times in four

    @st.composite
    def mapped(draw: st.DrawFn, case: schemathesis.Case) -> schemathesis.Case:
        meta = case.meta
        if meta is None or meta.phase.name is TestPhase.STATEFUL:  # links bring the ids there
            return case
        if case.path_parameters and not meta.is_negative_at(ParameterLocation.PATH):
            params = dict(case.path_parameters)
            for name, pool in path_pools.items():
                if _is_id(params.get(name)) and draw(often):
                    params[name] = draw(pool)
            case.path_parameters = params
        body = case.body
        if isinstance(body, dict) and not meta.is_negative_at(ParameterLocation.BODY):
            body = dict(body)
            if _is_id(body.get("team_id")) and draw(st.booleans()):
                body["team_id"] = draw(st.sampled_from(seeded.team_ids))
            if _is_id(body.get("user_id")) and draw(st.booleans()):
                body["user_id"] = draw(st.sampled_from(seeded.user_ids))
            if _is_id(body.get("version")) and draw(st.booleans()):
                body["version"] = draw(st.sampled_from(seeded.versions))
            if _is_id(body.get("patient_id")) and draw(often):  # a session's, an experiment's
                body["patient_id"] = seeded.patient_id
            if _is_id(body.get("profile_version")) and draw(st.booleans()):
                body["profile_version"] = draw(st.sampled_from(seeded.versions))
            if "base_version" in body and (body["base_version"] is None
                                           or _is_id(body["base_version"])) and draw(often):
                body["base_version"] = _latest(seeded)
            if "username" in body and "password" in body and draw(st.integers(0, 2)) == 0:
                body["username"], body["password"] = seeded.login
            if "spec" in body and draw(st.booleans()):
                gain = draw(st.floats(0.2, 20.0, allow_nan=False))
                body["spec"] = TuningProfile(device=DeviceSettings(gain_bicep=gain)).model_dump(
                    mode="json", by_alias=True)
            if body.get("format") in ("fis", "fcl", "fll") and draw(often):
                preset = f_Ed() if body.get("controller") == "f_Ed" else f_Eo()
                body["content"] = formats.dumps(preset, body["format"])
            case.body = body
        return case

    @schema.hook("flatmap_case")
    def _existing_rows(context: schemathesis.HookContext,
                       case: schemathesis.Case) -> st.SearchStrategy[schemathesis.Case]:
        return mapped(case)


def _onto_live_sessions(case: schemathesis.Case, seeded: Seeded) -> None:
    """The examples and coverage phases' cases are made when the tests are collected, before
    any session runs (the flatmap hook does not see them), and name the seeded stopped and
    interrupted sessions (ids 1 and 2: the schema's minimum, the examples' id). Put onto the
    running and e-stopped ones instead, their many valid requests reach the live state too;
    the fuzzing phase still maps onto all four. A recording's export keeps the stopped one
    (the recording of a session that ended) and gets the running one (the recording so far)."""
    meta, params = case.meta, case.path_parameters or {}
    if meta is None or meta.phase.name not in (TestPhase.EXAMPLES, TestPhase.COVERAGE) \
            or "session_id" not in params or "running" not in seeded.sessions:
        return
    ids = {role: str(seeded.sessions[role]) for role in SESSION_ROLES}
    onto = ({ids["empty"]: "running"} if case.operation.path.endswith(RECORDINGS) else
            {ids["stopped"]: "running", ids["empty"]: "estopped"})
    role = onto.get(str(params["session_id"]))
    if role is not None:
        case.path_parameters = {**params, "session_id": seeded.sessions[role]}


def _load(seeded: Seeded) -> schemathesis.BaseSchema:
    schema = schemathesis.openapi.from_asgi("/openapi.json", seeded.app, config=_config())
    _attach_hooks(schema, seeded)
    return schema


# Loaded at import: schemathesis' fixture-based lazy loading reads a pytest internal
# (Node._nodeid) that pytest 9 no longer has.
admin_schema = _load(server())
anonymous_schema = _load(server())


# The fixtures live here, not in a conftest.py: without __init__.py files every conftest.py is
# the module "conftest", and a second one would shadow tests/conftest.py, which
# tests/test_checks.py imports helpers from.


def assert_all_ended(app: FastAPI) -> None:
    """End what the app still runs, as its lifespan's shut-down does, and check that no device
    loop, recording writer or experiment process outlives it."""
    app.state.session_manager.shutdown()
    app.state.experiments.shutdown()
    assert not app.state.session_manager.all()
    threads = [t.name for t in threading.enumerate()
               if re.fullmatch(r"session-\d+|recording-\d+-.+", t.name)]
    assert not threads, f"still running: {threads}"
    jobs = app.state.experiments.futures
    assert all(job.done() for job in jobs.values()), "an experiment job outlived the run"


@pytest.fixture(scope="module")
def seeded() -> Iterator[Seeded]:
    seeded = server()
    yield seeded
    assert_all_ended(seeded.app)


@pytest.fixture(scope="module")
def fingerprint(seeded: Seeded) -> Callable[[Engine], str]:
    def settled(engine: Engine) -> str:
        settle(seeded.app)
        return db_fingerprint(engine)
    return settled


@pytest.fixture(autouse=True)
def live_sessions(request: pytest.FixtureRequest, seeded: Seeded) -> Iterator[None]:
    """For each session operation of the admin pass, a running and an e-stopped session
    (the previous operation's ended with its lifespan), all stopped again after it: what the
    operation started too, so no session outlives it."""
    label = getattr(request.node, "operation_label", None) or ""
    if not request.node.name.startswith("test_api_as_admin[") or \
            " /api/v1/sessions" not in label:
        yield
        return
    # An export of the running session's recording needs its first second written.
    start_live_sessions(seeded, recorded=label.endswith(RECORDINGS))
    try:
        yield
    finally:
        seeded.app.state.session_manager.shutdown()


#: Status codes the admin pass saw, per operation (checked by the last test).
SEEN: dict[str, Counter[int]] = defaultdict(Counter)


@admin_schema.parametrize()
def test_api_as_admin(case: schemathesis.Case, seeded: Seeded,
                      fingerprint: Callable[[Engine], str]) -> None:
    _onto_live_sessions(case, seeded)
    before = fingerprint(seeded.engine)
    response = case.call_and_validate(headers=seeded.auth)
    SEEN[case.operation.label][response.status_code] += 1
    if response.status_code >= 400 and case.operation.path != "/api/v1/auth/login":
        assert fingerprint(seeded.engine) == before, (
            f"{case.operation.label} answered {response.status_code} but changed the database")


@anonymous_schema.parametrize()
def test_api_without_token(case: schemathesis.Case, seeded: Seeded,
                           fingerprint: Callable[[Engine], str]) -> None:
    before = fingerprint(seeded.engine)
    response = case.call_and_validate()
    assert fingerprint(seeded.engine) == before or case.operation.path == "/api/v1/auth/login"
    if case.operation.path in UNPROTECTED:
        return
    if case.method.upper() != case.operation.method.upper():  # an unsupported-method probe
        assert response.status_code == 405
    elif response.status_code == 404 and response.json() == {"detail": "Not Found"}:
        # No route has this path: {version:int} takes digits only, like any unknown URL.
        assert not str((case.path_parameters or {}).get("version", "")).isdigit()
    else:  # whatever the body, even one that is not JSON: the token is checked first
        assert response.status_code == 401, (
            f"{case.operation.label} without a token answered {response.status_code}")
        assert response.headers.get("www-authenticate") == ["Bearer"]
        forged = case.call(headers={"Authorization": f"Bearer {seeded.token[:-4]}AAAA"})
        assert forged.status_code == 401, (
            f"{case.operation.label} with a forged token answered {forged.status_code}")
        assert fingerprint(seeded.engine) == before


def test_stateful(tmp_path: Path) -> None:
    """Sequences of calls along the links schemathesis infers (create, then read, patch...),
    on a server of their own that every sequence starts afresh: the same seeded database, no
    login attempts, no session or experiment job of an earlier sequence still running, so that
    Hypothesis, replaying a sequence, meets the same answers."""
    own = seed(tmp_path / "stateful.db")
    pristine = sqlite3.connect(":memory:")
    with closing(sqlite3.connect(tmp_path / "stateful.db")) as live:
        live.backup(pristine)
    schema = _load(own)

    class Admin(schema.as_state_machine()):  # type: ignore[misc]
        def setup(self) -> None:
            # What the last sequence started must end before its rows are rolled back:
            # a live session would record into a row that is gone (and a new session
            # could take its id), a job would write into another job's row.
            own.app.state.session_manager.shutdown()
            own.app.state.experiments.shutdown()
            own.engine.dispose()
            with closing(sqlite3.connect(tmp_path / "stateful.db")) as live:
                pristine.backup(live)
            for window in (own.app.state.login_limits.by_account,
                           own.app.state.login_limits.by_address):
                window._events.clear()

        def before_call(self, case: schemathesis.Case) -> None:
            # Schemathesis infers the link GET /audit -> /patients/{patient_id} from the audit
            # entries' patient_id, which is null for entries about no patient, and then sends
            # /patients/None as "valid" data. No id is no link: use the seeded patient's.
            if case.path_parameters and case.path_parameters.get("patient_id", 0) is None:
                case.path_parameters = {**case.path_parameters, "patient_id": own.patient_id}

        def get_call_kwargs(self, case: schemathesis.Case) -> dict[str, Any]:
            return {**super().get_call_kwargs(case), "headers": own.auth}


    try:
        Admin.run(settings=hypothesis.settings(max_examples=25, stateful_step_count=10,
                                               deadline=None, derandomize=True, database=None))
    finally:
        own.app.state.session_manager.shutdown()
        own.app.state.experiments.shutdown()
        own.engine.dispose()
        pristine.close()
    assert_all_ended(own.app)


def test_admin_pass_reached_the_handlers() -> None:
    """Every operation answered 2xx at least once as admin: the ids and bodies the hooks map
    onto existing rows get past validation, authentication and the 404s."""
    if not SEEN:
        pytest.skip("the admin pass did not run")
    print("\n".join(f"{label}: {dict(sorted(codes.items()))}" for label, codes in SEEN.items()))
    missing = [label for label, codes in SEEN.items()
               if not any(200 <= code < 300 for code in codes)]
    assert not missing, f"never a 2xx: {missing}"
