"""Bad input to every write route: 422 naming the field (or, for rule-base check failures, the
rule and term in the findings), and not one row of the database changed."""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Callable
from typing import Any

import pytest
from srvkit import API, PASSWORD, World, default_spec, names_field, snapshot

from core_fuzzy import formats
from sim_device.settings import TuningProfile

P = f"{API}/patients"


def spec_with(change: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    spec = default_spec()
    change(spec)
    return spec


def f_ed(spec: dict[str, Any]) -> dict[str, Any]:
    return spec["controllers"]["f_Ed"]


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """A change that sets the dotted ``path`` (list indexes as numbers) to ``value``."""

    def change(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = doc
        for p in parents:
            node = node[int(p)] if p.isdigit() else node[p]
        node[int(last) if last.isdigit() else last] = value

    return change


def _del(key: str) -> Callable[[dict[str, Any]], None]:
    return lambda doc: doc.pop(key)


def _profile(w: World, **over: Any) -> dict[str, Any]:
    body = {"base_version": 1, "reason": "a valid reason", "spec": default_spec()}
    body.update(over)
    return body


def _spec(change: Callable[[dict[str, Any]], None]) -> Callable[[World], dict[str, Any]]:
    return lambda w: _profile(w, spec=spec_with(change))


def _contradicting(spec: dict[str, Any]) -> None:
    rules = f_ed(spec)["rules"]
    rules.append({**copy.deepcopy(rules[0]), "then": "decrease"})


def _three_inputs(spec: dict[str, Any]) -> None:
    extra = copy.deepcopy(f_ed(spec)["inputs"][0])
    extra["name"] = "extra"
    f_ed(spec)["inputs"].append(extra)


# (case id, method, url(world), body(world) or raw bytes, the field the error names)
# The field is a location: the last elements of a pydantic error's "loc".
CASES: list[tuple[str, str, Callable[[World], str], Any, tuple[Any, ...]]] = []


def case(name: str, method: str, url: Callable[[World], str], body: Any,
         field: tuple[Any, ...]) -> None:
    CASES.append((name, method, url, body, field))


def users(w: World) -> str:
    return f"{API}/users"


def user(w: World) -> str:
    return f"{API}/users/{w.view_a.id}"


def teams(w: World) -> str:
    return f"{API}/care-teams"


def members(w: World) -> str:
    return f"{API}/care-teams/{w.team_a}/members"


def patients(w: World) -> str:
    return P


def patient(w: World) -> str:
    return f"{P}/{w.patient_a}"


def profiles(w: World) -> str:
    return f"{P}/{w.patient_a}/profiles"


def active(w: World) -> str:
    return f"{P}/{w.patient_a}/profiles/active"


def imports(w: World) -> str:
    return f"{P}/{w.patient_a}/profiles/import"


NEW_USER = {"email": "new@clinic.example", "role": "viewer", "password": PASSWORD}
for name, body, field in [
    ("missing email", {"role": "viewer", "password": PASSWORD}, ("email",)),
    ("not an email", {**NEW_USER, "email": "not-an-email"}, ("email",)),
    ("email a number", {**NEW_USER, "email": 5}, ("email",)),
    ("unknown role", {**NEW_USER, "role": "superuser"}, ("role",)),
    ("short password", {**NEW_USER, "password": "short"}, ("password",)),
    ("password a number", {**NEW_USER, "password": 12345678901234}, ("password",)),
    ("full_name a number", {**NEW_USER, "full_name": 5}, ("full_name",)),
    ("full_name too long", {**NEW_USER, "full_name": "x" * 201}, ("full_name",)),
    ("unknown field", {**NEW_USER, "is_admin": True}, ("is_admin",)),
    ("not an object", [NEW_USER], ()),
]:
    case(f"create user: {name}", "POST", users, body, field)

for name, body, field in [
    ("is_active a string", {"is_active": "false"}, ("is_active",)),
    ("is_active 0", {"is_active": 0}, ("is_active",)),
    ("unknown role", {"role": "root"}, ("role",)),
    ("short password", {"password": "short"}, ("password",)),
    ("email is not changeable", {"email": "x@clinic.example"}, ("email",)),
    ("full_name a list", {"full_name": ["a"]}, ("full_name",)),
]:
    case(f"update user: {name}", "PATCH", user, body, field)
case("update user: id 0", "PATCH", lambda w: f"{API}/users/0", {}, ("user_id",))
case("update user: id not a number", "PATCH", lambda w: f"{API}/users/abc", {}, ("user_id",))
case("update user: id beyond 32 bits", "PATCH", lambda w: f"{API}/users/{2**31}", {},
     ("user_id",))

for name, body, field in [
    ("empty name", {"name": ""}, ("name",)),
    ("blank name", {"name": "   "}, ("name",)),
    ("name a number", {"name": 5}, ("name",)),
    ("name too long", {"name": "x" * 121}, ("name",)),
    ("missing name", {}, ("name",)),
    ("unknown field", {"name": "Ward", "members": [1]}, ("members",)),
]:
    case(f"create team: {name}", "POST", teams, body, field)

for name, body, field in [
    ('user_id "2"', {"user_id": "2"}, ("user_id",)),
    ("user_id true", {"user_id": True}, ("user_id",)),
    ("user_id 1.5", {"user_id": 1.5}, ("user_id",)),
    ("user_id 0", {"user_id": 0}, ("user_id",)),
    ("missing user_id", {}, ("user_id",)),
]:
    case(f"add member: {name}", "POST", members, body, field)
case("remove member: team id not a number", "DELETE",
     lambda w: f"{API}/care-teams/abc/members/1", None, ("team_id",))
case("remove member: user id 0", "DELETE",
     lambda w: f"{API}/care-teams/{w.team_a}/members/0", None, ("user_id",))

NEW_PATIENT = {"code": "P-1", "team_id": 1, "notes": ""}
for name, body, field in [
    ('team_id "1"', {**NEW_PATIENT, "team_id": "1"}, ("team_id",)),
    ("team_id false", {**NEW_PATIENT, "team_id": False}, ("team_id",)),
    ("team_id 0", {**NEW_PATIENT, "team_id": 0}, ("team_id",)),
    ("empty code", {**NEW_PATIENT, "code": ""}, ("code",)),
    ("code with blanks inside", {**NEW_PATIENT, "code": "P 1"}, ("code",)),
    ("code too long", {**NEW_PATIENT, "code": "P" * 65}, ("code",)),
    ("code a number", {**NEW_PATIENT, "code": 42}, ("code",)),
    ("notes a number", {**NEW_PATIENT, "notes": 1}, ("notes",)),
    ("notes too long", {**NEW_PATIENT, "notes": "x" * 10_001}, ("notes",)),
    ("missing code", {"team_id": 1}, ("code",)),
    ("no active_version by hand", {**NEW_PATIENT, "active_version": 1}, ("active_version",)),
]:
    case(f"create patient: {name}", "POST", patients, body, field)

for name, body, field in [
    ("moving to another team", {"team_id": 2}, ("team_id",)),
    ("code with a slash", {"code": "P/1"}, ("code",)),
    ("notes too long", {"notes": "x" * 10_001}, ("notes",)),
    ("active_version by hand", {"active_version": 1}, ("active_version",)),
]:
    case(f"update patient: {name}", "PATCH", patient, body, field)
case("update patient: id -1", "PATCH", lambda w: f"{P}/-1", {}, ("patient_id",))

for name, over, field in [
    ('base_version "1"', {"base_version": "1"}, ("base_version",)),
    ("base_version true", {"base_version": True}, ("base_version",)),
    ("base_version 1.5", {"base_version": 1.5}, ("base_version",)),
    ("base_version 0", {"base_version": 0}, ("base_version",)),
    ("reason blank", {"reason": "   "}, ("reason",)),
    ("reason too short", {"reason": "ok"}, ("reason",)),
    ("reason a number", {"reason": 123}, ("reason",)),
    ("spec null", {"spec": None}, ("spec",)),
    ("unknown field", {"author_id": 1}, ("author_id",)),
]:
    case(f"save profile: {name}", "POST", profiles, functools.partial(_profile, **over), field)


def _without(key: str, w: World) -> dict[str, Any]:
    return {k: v for k, v in _profile(w).items() if k != key}


for key in ("base_version", "reason", "spec"):
    case(f"save profile: missing {key}", "POST", profiles, functools.partial(_without, key),
         (key,))

for name, change, field in [
    ("gain false", _set("device.gain_bicep", False), ("device", "gain_bicep")),
    ('gain "2.0"', _set("device.gain_bicep", "2.0"), ("device", "gain_bicep")),
    ("gain above 20", _set("device.gain_tricep", 25.0), ("device", "gain_tricep")),
    ("gain below 0.2", _set("device.gain_bicep", 0.1), ("device", "gain_bicep")),
    ("threshold 0", _set("device.threshold_bicep", 0.0), ("device", "threshold_bicep")),
    ("k_p true", _set("device.k_p", True), ("device", "k_p")),
    ("unknown mode", _set("device.mode", "turbo"), ("device", "mode")),
    ("unknown device field", _set("device.turbo", 1), ("device", "turbo")),
    ("tuner enabled 1", _set("tuner.enabled", 1), ("tuner", "enabled")),
    ("tuner period 0", _set("tuner.period_s", 0.0), ("tuner", "period_s")),
    ("gain floor above ceiling", lambda s: s["tuner"].update(gain_floor=5.0, gain_ceiling=4.0),
     ("tuner",)),
    ('rule weight "1"', _set("controllers.f_Ed.rules.0.weight", "1"),
     ("f_Ed", "rules", 0, "weight")),
    ("rule weight 2", _set("controllers.f_Ed.rules.0.weight", 2.0),
     ("f_Ed", "rules", 0, "weight")),
    ('negated "no"', _set("controllers.f_Ed.rules.0.if.0.negated", "no"),
     ("rules", 0, "if", 0, "negated")),
    ("sigma false", _set("controllers.f_Ed.inputs.0.terms.0.mf.sigma", False),
     ("terms", 0, "mf")),
    ("sigma 0", _set("controllers.f_Ed.inputs.0.terms.0.mf.sigma", 0.0),
     ("terms", 0, "mf")),
    ("constant false", _set("controllers.f_Eo.output.terms.0.consequent.value", False),
     ("f_Eo", "output", "terms", 0, "consequent")),
    ("reversed range", _set("controllers.f_Ed.inputs.1.range", [20.0, 1.0]),
     ("f_Ed", "inputs", 1)),
    ("three inputs", _three_inputs, ("controllers",)),
    ("unknown controller", _set("controllers.f_Ex", {}), ("controllers", "f_Ex")),
]:
    case(f"save profile: {name}", "POST", profiles, _spec(change), field)


case("save profile: not JSON", "POST", profiles, lambda w: b"{base_version: 1", ())

for name, body, field in [
    ('version "1"', {"version": "1", "reason": "valid reason"}, ("version",)),
    ("version true", {"version": True, "reason": "valid reason"}, ("version",)),
    ("version 0", {"version": 0, "reason": "valid reason"}, ("version",)),
    ("missing reason", {"version": 1}, ("reason",)),
    ("reason too short", {"version": 1, "reason": "no"}, ("reason",)),
    ("unknown field", {"version": 1, "reason": "valid reason", "force": True}, ("force",)),
]:
    case(f"activate: {name}", "PUT", active, body, field)

FIS = formats.dumps(TuningProfile().controllers.f_Ed, "fis")
IMPORT = {"base_version": 1, "reason": "from MATLAB", "controller": "f_Ed", "format": "fis",
          "content": FIS}
for name, body, field in [
    ("unknown controller", {**IMPORT, "controller": "f_Ex"}, ("controller",)),
    ("unknown format", {**IMPORT, "format": "mat"}, ("format",)),
    ("empty content", {**IMPORT, "content": ""}, ("content",)),
    ("content a number", {**IMPORT, "content": 5}, ("content",)),
    ('base_version "1"', {**IMPORT, "base_version": "1"}, ("base_version",)),
    ("missing reason", {k: v for k, v in IMPORT.items() if k != "reason"}, ("reason",)),
]:
    case(f"import: {name}", "POST", imports, body, field)

case("login: missing password", "POST", lambda w: f"{API}/auth/login",
     {"__form__": {"username": "admin@clinic.example"}}, ("password",))
case("login: JSON instead of a form", "POST", lambda w: f"{API}/auth/login",
     {"username": "admin@clinic.example", "password": PASSWORD}, ("username",))


def send(client, world: World, method: str, url: Callable[[World], str], body: Any) -> Any:
    if callable(body):
        body = body(world)
    kwargs: dict[str, Any] = {}
    if isinstance(body, bytes):
        kwargs = {"content": body, "headers": {**world.admin.headers,
                                               "Content-Type": "application/json"}}
    elif isinstance(body, dict) and "__form__" in body:
        kwargs = {"data": body["__form__"], "headers": world.admin.headers}
    elif body is not None:
        kwargs = {"json": body, "headers": world.admin.headers}
    else:
        kwargs = {"headers": world.admin.headers}
    return client.request(method, url(world), **kwargs)


@pytest.mark.parametrize(("method", "url", "body", "field"),
                         [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_422_naming_the_field_and_changes_nothing(
        client, world, engine, method, url, body, field) -> None:
    before = snapshot(engine)
    r = send(client, world, method, url, body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, list) and detail, detail
    assert all(e["msg"] for e in detail)
    if field:
        assert names_field(r, *field), (field, [e["loc"] for e in detail])
    assert snapshot(engine) == before


# --- the rule-base checks: valid JSON, but a controller that must not be saved --------------

def _unknown_term(spec: dict[str, Any]) -> None:
    f_ed(spec)["rules"][1]["if"][1]["term"] = "enormous"


def _unknown_input(spec: dict[str, Any]) -> None:
    f_ed(spec)["rules"][2]["if"][0]["input"] = "I_x"


def _unknown_output(spec: dict[str, Any]) -> None:
    spec["controllers"]["f_Eo"]["rules"][0]["then"] = "explode"


CHECKS = [
    ("rule names an unknown term", _unknown_term,
     {"controller": "f_Ed", "check": "unknown-term", "rule": 2, "variable": "G_d",
      "term": "enormous"}),
    ("rule names an unknown input", _unknown_input,
     {"controller": "f_Ed", "check": "unknown-input", "rule": 3, "variable": "I_x"}),
    ("rule concludes an unknown output term", _unknown_output,
     {"controller": "f_Eo", "check": "unknown-term", "rule": 1, "term": "explode"}),
    ("two contradicting rules", _contradicting,
     {"controller": "f_Ed", "check": "consistency", "rule": 7}),
]


@pytest.mark.parametrize(("change", "expect"), [c[1:] for c in CHECKS],
                         ids=[c[0] for c in CHECKS])
def test_check_errors_are_422_with_the_findings_and_change_nothing(
        client, world, engine, change, expect) -> None:
    before = snapshot(engine)
    r = client.post(profiles(world), headers=world.clin_a.headers,
                    json=_profile(world, spec=spec_with(change)))
    assert r.status_code == 422, r.text
    body = r.json()
    assert set(body) == {"detail", "findings"} and isinstance(body["detail"], str)
    assert body["findings"] and all(f["severity"] == "error" for f in body["findings"])
    assert any(all(f.get(k) == v for k, v in expect.items()) for f in body["findings"]), body
    assert f"rule {expect['rule']}" in body["detail"]
    assert snapshot(engine) == before


def test_import_check_errors_and_unreadable_files_change_nothing(client, world, engine) -> None:
    before = snapshot(engine)
    lines = FIS.splitlines()
    rules_at = lines.index("[Rules]")
    contradicting = "\n".join([*lines, lines[rules_at + 1].replace(", 5 ", ", 1 ")]) + "\n"
    contradicting = contradicting.replace("NumRules=6", "NumRules=7")
    r = client.post(imports(world), headers=world.clin_a.headers,
                    json={**IMPORT, "content": contradicting})
    assert r.status_code == 422, r.text
    assert any(f["check"] == "consistency" and f["rule"] == 7 for f in r.json()["findings"])

    for bad in ("this is not a controller", FIS[: len(FIS) // 2],
                FIS.replace("NumInputs=2", "NumInputs=3")):
        r = client.post(imports(world), headers=world.clin_a.headers,
                        json={**IMPORT, "content": bad})
        assert r.status_code == 422, r.text
        assert "f_Ed.fis" in r.json()["detail"]  # the error names the file it read

    # a readable controller with one input is not an f_Ed
    one_input = formats.dumps(_one_input_controller(), "fis")
    r = client.post(imports(world), headers=world.clin_a.headers,
                    json={**IMPORT, "content": one_input})
    assert r.status_code == 422 and "two inputs" in r.json()["detail"]
    assert snapshot(engine) == before


def _one_input_controller() -> Any:
    spec = TuningProfile().controllers.f_Ed.model_dump(by_alias=True)
    spec["inputs"] = spec["inputs"][:1]
    spec["rules"] = [{"if": [c for c in r["if"] if c["input"] == "I_h"], "then": r["then"]}
                     for r in spec["rules"][:2] + spec["rules"][3:4]]
    from core_fuzzy.spec import ControllerSpec

    return ControllerSpec.model_validate(spec)


def test_oversized_body_is_413_and_changes_nothing(client, world, engine) -> None:
    before = snapshot(engine)
    r = client.post(patients(world), headers={**world.admin.headers,
                                              "Content-Type": "application/json"},
                    content=b'{"code": "P-1", "team_id": 1, "notes": "' + b"x" * (3 << 20)
                    + b'"}')
    assert r.status_code == 413
    assert snapshot(engine) == before


NON_FINITE = [
    ("profile gain NaN", profiles, lambda w: _profile(w, spec=spec_with(
        _set("device.gain_bicep", float("nan")))), ("device", "gain_bicep")),
    ("profile gain Infinity", profiles, lambda w: _profile(w, spec=spec_with(
        _set("device.gain_bicep", float("inf")))), ("device", "gain_bicep")),
    ("patient team_id NaN", patients, lambda w: {**NEW_PATIENT, "team_id": float("nan")},
     ("team_id",)),
]


@pytest.mark.parametrize(("url", "body", "field"), [c[1:] for c in NON_FINITE],
                         ids=[c[0] for c in NON_FINITE])
def test_non_finite_numbers_are_422_not_500(raw_client, world, engine, url, body,
                                            field) -> None:
    """Python's JSON parser takes the bare literals NaN and Infinity, and the 422 must still
    be rendered although the offending input cannot be echoed as JSON (a 500 at 33b13b3)."""
    text = json.dumps(body(world))
    assert "NaN" in text or "Infinity" in text
    before = snapshot(engine)
    r = raw_client.post(url(world), content=text.encode(), headers={
        **world.admin.headers, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert names_field(r, *field)
    assert snapshot(engine) == before


BODY_ROUTES = [("POST", users), ("PATCH", user), ("POST", teams), ("POST", members),
               ("POST", patients), ("PATCH", patient), ("POST", profiles), ("PUT", active),
               ("POST", imports)]
UNREADABLE = {"not JSON": b"{base_version: 1", "not UTF-8": b'{"notes": "\xff\xfe"}',
              "empty": b"", "a bare string": b'"hello"'}


@pytest.mark.parametrize(("method", "url"), BODY_ROUTES,
                         ids=[f"{m} {u.__name__}" for m, u in BODY_ROUTES])
def test_unreadable_bodies_are_refused_and_change_nothing(client, world, engine, method,
                                                          url) -> None:
    before = snapshot(engine)
    for name, raw in UNREADABLE.items():
        r = client.request(method, url(world), content=raw, headers={
            **world.admin.headers, "Content-Type": "application/json"})
        assert r.status_code in (400, 422), (name, r.status_code, r.text)
        assert r.headers["content-type"].startswith("application/json"), name
    r = client.request(method, url(world), data={"reason": "a form, not JSON"},
                       headers=world.admin.headers)
    assert r.status_code in (400, 415, 422), r.text
    assert snapshot(engine) == before


@pytest.mark.parametrize(("method", "url"), BODY_ROUTES,
                         ids=[f"{m} {u.__name__}" for m, u in BODY_ROUTES])
def test_no_token_is_401_even_with_an_unreadable_body(client, world, method, url) -> None:
    """Authentication comes before reading the body (a 422 at 33b13b3)."""
    r = client.request(method, url(world), content=b"{not json",
                       headers={"Content-Type": "application/json"})
    assert r.status_code == 401, r.text
