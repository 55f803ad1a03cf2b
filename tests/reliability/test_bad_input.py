"""Bad input through the REST API and the library loaders: malformed .fis/.fcl/.fll files,
oversized request bodies and generated profile specs each get a clear refusal (a 4xx or a
FormatError naming the line and the construct), never a server error, and nothing is written.

The whole API under every schemathesis check is tests/server_schemathesis; this module is what
a schema cannot say. Its fixtures are its own (this directory's conftest.py belongs to the
fault and load suites); the helpers come from tests/security/seckit.py."""

from __future__ import annotations

import json
import random
import re
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "security"))

import seckit  # the path above; it adds tests/server for srvkit
import srvkit

from core_fuzzy import FormatError, formats
from core_fuzzy.formats._common import MAX_MESSAGE
from core_fuzzy.presets import f_Ed
from server.app import MAX_BODY, create_app

API = srvkit.API
FORMATS = ("fis", "fcl", "fll")
#: How long reading one file may take, however large (the API's limit is 10^6 characters).
PARSE_S = 5.0
#: Generated profile specs per database backend (PostgreSQL's round trips cost more).
SPEC_EXAMPLES = {"sqlite": 250, "postgresql": 150}


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seckit.clean_environment(monkeypatch, tmp_path)


# --- the malformed files --------------------------------------------------------------------

#: Per format: (what to find in the exported f_Ed, the line it is on) for the edits below.
SITES = {
    "fis": {"param": "[0.3 0.0]", "name": "Name='G_d'", "term": "MF2='normal'",
            "section": "[Input2]", "rule": "2 1, 5 (1.0) : 1"},
    "fcl": {"param": "gauss 0.0 0.3", "name": "G_d : REAL", "term": "TERM normal",
            "section": "FUZZIFY G_d", "rule": "IF I_h IS movement AND G_d IS resistant"},
    "fll": {"param": "Gaussian 0.0 0.3", "name": "InputVariable: G_d", "term": "term: normal",
            "section": "InputVariable: G_d", "rule": "if I_h is movement and G_d is resistant"},
}


def _valid(fmt: str) -> str:
    return formats.dumps(f_Ed(), fmt)


def _sub(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def _param(fmt: str, value: str) -> str:
    """The exported f_Ed with the first membership parameter replaced by ``value``."""
    text, site = _valid(fmt), SITES[fmt]["param"]
    new = {"fis": f"[0.3 {value}]", "fcl": f"gauss {value} 0.3",
           "fll": f"Gaussian {value} 0.3"}[fmt]
    return _sub(text, site, new)


def _deep(fmt: str, depth: int, word: str = "(") -> str:
    text, rule = _valid(fmt), SITES[fmt]["rule"]
    first = rule.split(" AND ")[0].split(" and ")[0]  # "IF I_h IS movement"
    head, clause = first.split(" ", 1)
    nested = ("NOT " * depth + clause) if word == "NOT" else "(" * depth + clause + ")" * depth
    return _sub(text, first, f"{head} {nested}")


def _many_rules(fmt: str, n: int) -> str:
    text, rule = _valid(fmt), SITES[fmt]["rule"]
    line = next(ln for ln in text.splitlines() if rule in ln)
    if fmt == "fcl":
        extra = "\n".join(line.replace("RULE 1 :", f"RULE {k} :") for k in range(7, 7 + n))
    else:
        extra = "\n".join([line] * n)
    if fmt == "fis":  # a file that agrees with itself: only the spec's limit is broken
        text = _sub(text, "NumRules=6", f"NumRules={n + 6}")
    return _sub(text, line, line + "\n" + extra)


def _garbage(seed: int, n: int = 4096) -> str:
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n)).decode("latin-1")


def malformed(fmt: str) -> dict[str, str]:
    """Broken variants of the exported f_Ed in ``fmt``: name -> text."""
    valid, site = _valid(fmt), SITES[fmt]
    n = len(valid)
    cases = {
        "empty": "",
        "blank lines only": "\n\n   \n",
        "truncated to its first line": valid.splitlines()[0] + "\n",
        **{f"truncated at {p} %": valid[:n * p // 100] for p in (10, 35, 60, 85, 97)},
        "binary garbage": _garbage(1),
        "binary garbage after a valid start": valid[:n // 3] + _garbage(2),
        "NUL bytes in a name": _sub(valid, site["name"], site["name"].replace("G_d", "G\x00d")),
        "UTF-16 read as Latin-1": valid.encode("utf-16").decode("latin-1"),
        "UTF-32 read as Latin-1": valid.encode("utf-32").decode("latin-1"),
        "a name in another script": _sub(valid, site["name"],
                                         site["name"].replace("G_d", "Г_д")),
        "a number past float range": _param(fmt, "1e400"),
        "a 400-digit number": _param(fmt, "9" * 400),
        "a negative number past float range": _param(fmt, "-1e999"),
        "NaN": _param(fmt, "NaN"),
        "nan": _param(fmt, "nan"),
        "inf": _param(fmt, "inf"),
        "-Infinity": _param(fmt, "-Infinity"),
        "a hex number": _param(fmt, "0x1p3"),
        "two inputs of one name": _sub(valid, site["name"],
                                       site["name"].replace("G_d", "I_h")),
        "two terms of one name": _sub(valid, site["term"],
                                      site["term"].replace("normal", "resistant")),
        "a section twice": valid + "\n" + valid[valid.index(site["section"]):],
        "more rules than a spec holds": _many_rules(fmt, 4200),
        "a 900 000-character line": _sub(valid, site["name"],
                                         site["name"].replace("G_d", "G" * 900_000)),
    }
    if fmt == "fis":
        cases["an unknown section"] = valid + "\n[Plugins]\nName='x'\n"
        cases["an unknown key"] = _sub(valid, "NumInputs=2", "NumInputs=2\nColour='blue'")
        cases["a rule with 5000 fields"] = _sub(valid, site["rule"],
                                                " ".join(["1"] * 5000) + ", 5 (1.0) : 1")
    if fmt == "fcl":
        cases["an unknown block"] = _sub(valid, "END_FUNCTION_BLOCK",
                                         "VAR_TEMP\n x : REAL;\nEND_VAR\nEND_FUNCTION_BLOCK")
        cases["an unclosed comment"] = valid.replace("END_FUNCTION_BLOCK", "(* open")
        cases["5000 nested parentheses"] = _deep(fmt, 5000)
        cases["5000 nested NOTs"] = _deep(fmt, 5000, "NOT")
    if fmt == "fll":
        cases["an unknown section"] = valid + "Plugin: x\n  colour: blue\n"
        cases["an unknown property"] = _sub(valid, "  lock-range: true",
                                            "  lock-range: true\n  colour: blue")
        cases["5000 nested parentheses"] = _deep(fmt, 5000)
    return cases


CASES = [(fmt, name) for fmt in FORMATS for name in malformed(fmt)]


def _case_id(case: tuple[str, str]) -> str:
    return f"{case[0]}: {case[1]}"


def _is_clear(message: str) -> bool:
    """A message that says where (a line) and stays readable (bounded, however long the
    offending text was)."""
    return re.search(r"line \d+", message) is not None and len(message) <= MAX_MESSAGE + 200


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_the_library_refuses_a_malformed_file_saying_where(case) -> None:
    """formats.loads refuses each malformed file with a FormatError naming its line and the
    construct, quickly and with a bounded message, never another exception."""
    fmt, name = case
    text = malformed(fmt)[name]
    t0 = time.monotonic()
    with pytest.raises(FormatError) as info:
        formats.loads(text, fmt, source=f"f_Ed.{fmt}")
    assert time.monotonic() - t0 < PARSE_S
    exc = info.value
    assert exc.line is not None and exc.line >= 1 and exc.construct, str(exc)[:300]
    assert _is_clear(str(exc)), str(exc)[:300]


@pytest.mark.parametrize("fmt", FORMATS)
def test_the_file_reader_refuses_undecodable_and_binary_files(fmt, tmp_path) -> None:
    """formats.read on a file of random bytes, one in UTF-16 and one truncated mid-character
    raises a FormatError with a line (never a UnicodeDecodeError), and a UTF-8 file with a
    byte-order mark still reads."""
    files = {"random bytes": bytes(random.Random(3).randrange(256) for _ in range(2048)),
             "UTF-16": _valid(fmt).encode("utf-16"),
             "cut mid-character": _valid(fmt).replace("G_d", "G_dé").encode()[:-1][:300]}
    for name, data in files.items():
        path = tmp_path / f"{name.replace(' ', '_')}.{fmt}"
        path.write_bytes(data)
        with pytest.raises(FormatError) as info:
            formats.read(path)
        assert info.value.line is not None, (name, str(info.value)[:200])
    bom = tmp_path / f"bom.{fmt}"
    bom.write_bytes(b"\xef\xbb\xbf" + _valid(fmt).encode())
    assert formats.read(bom).name == "f_Ed"


# --- through the API ------------------------------------------------------------------------


class Api:
    """An app on a seeded database and an in-process client that sees server errors as 500s."""

    def __init__(self, url: str, backend: str) -> None:
        self.backend = backend
        self.app = create_app(srvkit.make_settings(url, create_demo=False,
                                                   session_rt_priority=0), migrate=True)
        self.world = srvkit.seed(self.app.state.sessions, self.app.state.settings)
        self.client = srvkit.TestClient(self.app, raise_server_exceptions=False)
        self.latest = 1  # patient A's newest version

    @property
    def engine(self) -> Any:
        return self.app.state.engine

    def close(self) -> None:
        self.app.state.session_manager.shutdown()
        self.engine.dispose()


@pytest.fixture(scope="module")
def sqlite_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    api = Api(f"sqlite:///{tmp_path_factory.mktemp('bad-input') / 'api.db'}", "sqlite")
    with api.client:
        yield api
    api.close()


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def api(request: pytest.FixtureRequest, sqlite_api: Api) -> Iterator[Api]:
    if request.param == "sqlite":
        yield sqlite_api
        return
    with seckit.pg_schema("badinput") as url:
        pg = Api(seckit.migrated(url), "postgresql")
        with pg.client:
            yield pg
        pg.close()


def _import(api: Api, fmt: str, content: str) -> Any:
    w = api.world
    return api.client.post(f"{API}/patients/{w.patient_a}/profiles/import",
                           headers=w.clin_a.headers, json={
                               "base_version": api.latest, "reason": "bad input test",
                               "controller": "f_Ed", "format": fmt, "content": content})


@pytest.mark.parametrize("fmt", FORMATS)
def test_the_api_refuses_each_malformed_file_and_writes_nothing(sqlite_api, fmt,
                                                                record_property) -> None:
    """Importing each malformed file through the API gets 422 whose detail names the line and
    the construct (never a 500), and leaves every table as it was."""
    before = srvkit.snapshot(sqlite_api.engine)
    cases = malformed(fmt)
    for name, text in cases.items():
        r = _import(sqlite_api, fmt, text)
        assert r.status_code == 422, (name, r.status_code, r.text[:300])
        if not text:  # the request's own validation: content has at least one character
            assert srvkit.names_field(r, "body", "content"), r.text
            continue
        detail = r.json()["detail"]
        assert isinstance(detail, str) and _is_clear(detail), (name, str(detail)[:300])
        assert detail.startswith(f"f_Ed.{fmt}, line "), (name, detail[:100])
    too_big = _import(sqlite_api, fmt, _valid(fmt) + " " * 1_000_000)
    assert srvkit.names_field(too_big, "body", "content"), too_big.text[:300]
    assert srvkit.snapshot(sqlite_api.engine) == before
    record_property("tries", len(cases) + 1)


# --- oversized bodies -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(sqlite_api: Api) -> Iterator[seckit.Served]:
    server = seckit.Served(sqlite_api.app)
    server.start()
    yield server
    server.stop()


def _raw(port: int, head: bytes, body: Iterator[bytes]) -> tuple[int | None, float]:
    """Send a request (``body`` in pieces, as they come) and read the status line; a server
    that answers early may close the connection while the body is still going out."""
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=seckit.WAIT_S) as s:
        try:
            s.sendall(head)
            for piece in body:
                s.sendall(piece)
        except (BrokenPipeError, ConnectionResetError):
            pass  # answered before the body was all sent: read the answer
        data = b""
        try:
            while b"\r\n" not in data:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        except (ConnectionResetError, TimeoutError):
            pass
    match = re.match(rb"HTTP/1\.1 (\d{3})", data)
    return (int(match.group(1)) if match else None), time.monotonic() - t0


def _head(path: str, token: str | None, content_type: str, length: int | None) -> bytes:
    lines = [f"POST {path} HTTP/1.1", "Host: 127.0.0.1", f"Content-Type: {content_type}",
             "Connection: close"]
    if token:
        lines.append(f"Authorization: Bearer {token}")
    lines.append(f"Content-Length: {length}" if length is not None
                 else "Transfer-Encoding: chunked")
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _chunked(pieces: Iterator[bytes]) -> Iterator[bytes]:
    for piece in pieces:
        yield b"%x\r\n%s\r\n" % (len(piece), piece)
    yield b"0\r\n\r\n"


def _json_body(size: int) -> bytes:
    """A JSON import request of exactly ``size`` bytes (its content is spaces)."""
    shell = json.dumps({"base_version": 1, "reason": "big", "controller": "f_Ed",
                        "format": "fis", "content": ""}).encode()
    return shell.replace(b'"content": ""', b'"content": "' + b" " * (size - len(shell)) + b'"')


def _pieces(data: bytes, size: int = 64 * 1024) -> Iterator[bytes]:
    for i in range(0, len(data), size):
        yield data[i:i + size]


def test_oversized_bodies_get_413_with_or_without_a_length(sqlite_api, served,
                                                          record_property) -> None:
    """A body over 2 MiB gets 413 whether Content-Length announces it (sent or not), it comes
    chunked without one (also behind a small first chunk, and as a login form), while a body
    at the limit is read (and refused on its merits); nothing is written and the server goes
    on serving."""
    w = sqlite_api.world
    path = f"{API}/patients/{w.patient_a}/profiles/import"
    token = w.clin_a.token
    over, at = _json_body(MAX_BODY + 1), _json_body(MAX_BODY)
    # fields under the form parser's own limit (1 MiB a field, answered with a 400 of its own)
    form = b"username=a%40b.example&" + b"&".join(
        b"f%d=" % k + b"x" * 900_000 for k in range(3))
    cases: dict[str, tuple[bytes, Iterator[bytes], int]] = {
        "announced, not sent": (_head(path, token, "application/json", len(over)), iter(()),
                                413),
        "announced and sent": (_head(path, token, "application/json", len(over)),
                               _pieces(over), 413),
        "chunked, no length": (_head(path, token, "application/json", None),
                               _chunked(_pieces(over)), 413),
        "chunked, a small first chunk": (_head(path, token, "application/json", None),
                                         _chunked(iter([over[:1], *_pieces(over[1:])])), 413),
        "chunked login form": (_head(f"{API}/auth/login", None,
                                     "application/x-www-form-urlencoded", None),
                               _chunked(_pieces(form)), 413),
        "announced login form": (_head(f"{API}/auth/login", None,
                                       "application/x-www-form-urlencoded", len(form)),
                                 _pieces(form), 413),
        "chunked, exactly the limit": (_head(path, token, "application/json", None),
                                       _chunked(_pieces(at)), 422),
        "announced, exactly the limit": (_head(path, token, "application/json", len(at)),
                                         _pieces(at), 422),
    }
    before = srvkit.snapshot(sqlite_api.engine)
    for name, (head, body, expected) in cases.items():
        status, took = _raw(served.port, head, body)
        assert status == expected, (name, status)
        assert took < 10, (name, took)
    assert srvkit.snapshot(sqlite_api.engine) == before
    with seckit.http(served.url) as c:
        assert c.get("/healthz").status_code == 200
    record_property("tries", len(cases))


# --- generated profile specs ----------------------------------------------------------------


def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every position in a JSON value (the root too)."""
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


def _get(value: Any, path: tuple) -> Any:
    for key in path:
        value = value[key]
    return value


NASTY = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -0.0, 1e308, -1e308, 5e-324, 2**63, -(2**63) - 1, 10**30]),
    st.integers(), st.booleans(), st.none(),
    st.text(max_size=20), st.sampled_from(["", "x" * 70, "I_h", "still", "é", "\ud800"]),
    st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.sampled_from(["kind", "name", "x"]), st.integers(-3, 3), max_size=2))


@st.composite
def profile_specs(draw: st.DrawFn) -> Any:
    """The paper's profile with 1-4 edits: a number nudged (often still valid), a value
    replaced by a hostile one, a key or an item dropped, an unknown key added, an item
    doubled (duplicate names)."""
    spec = srvkit.default_spec()
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(_paths(spec)))
        edit = draw(st.sampled_from(["nudge", "nudge", "replace", "drop", "add", "double"]))
        target = _get(spec, path)
        if edit == "nudge" and isinstance(target, float) and path:
            _get(spec, path[:-1])[path[-1]] = target * draw(st.floats(0.5, 1.5)) + draw(
                st.floats(-0.5, 0.5))
        elif edit == "replace" and path:
            _get(spec, path[:-1])[path[-1]] = draw(NASTY)
        elif edit == "drop" and path:
            parent = _get(spec, path[:-1])
            del parent[path[-1]]
        elif edit == "add" and isinstance(target, dict):
            target[draw(st.sampled_from(["extra", "note", "kind", "name"]))] = draw(NASTY)
        elif edit == "double" and isinstance(target, list) and target:
            target.append(json.loads(json.dumps(target[draw(st.integers(0, len(target) - 1))])))
    return spec


def _explains(r: Any) -> bool:
    """A 422 that says why: validation errors each with a location, or the checks' findings
    with at least one error."""
    body = r.json()
    if isinstance(body.get("detail"), list):
        return bool(body["detail"]) and all(e.get("loc") and e.get("msg") for e in body["detail"])
    findings = body.get("findings") or []
    return any(f["severity"] == "error" and f["message"] for f in findings)


def test_generated_profile_specs_get_201_or_a_422_that_writes_nothing(api,
                                                                      record_property) -> None:
    """Saving generated profile specs (the paper's with random edits, hostile values among them)
    through the API gets 201 (one version and one audit entry more) or 422 with the errors or
    findings and the database exactly as before, never a server error."""
    outcomes: dict[int, int] = {}
    w = api.world

    @settings(max_examples=SPEC_EXAMPLES[api.backend], deadline=None, database=None,
              derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(spec=profile_specs())
    def save(spec: Any) -> None:
        before = srvkit.snapshot(api.engine)
        # Encoded here, ASCII-only, as a browser's JSON.stringify would send it: httpx's own
        # encoder cannot carry a lone surrogate, and NaN goes out as the literal NaN.
        body = json.dumps({"base_version": api.latest, "reason": "generated", "spec": spec})
        r = api.client.post(f"{API}/patients/{w.patient_a}/profiles", content=body,
                            headers={**w.clin_a.headers, "Content-Type": "application/json"})
        outcomes[r.status_code] = outcomes.get(r.status_code, 0) + 1
        assert r.status_code in (201, 422), (r.status_code, r.text[:500])
        after = srvkit.snapshot(api.engine)
        if r.status_code == 422:
            assert _explains(r), r.text[:500]
            assert after == before
        else:
            api.latest = r.json()["version"]
            assert len(after["profile_versions"]) == len(before["profile_versions"]) + 1
            assert len(after["audit_log"]) == len(before["audit_log"]) + 1

    save()
    assert outcomes.get(201, 0) > 0 and outcomes.get(422, 0) > 0, outcomes  # both paths ran
    record_property("tries", sum(outcomes.values()))
    record_property("held", f"{outcomes.get(201, 0)} saved, {outcomes.get(422, 0)} refused "
                            "with reasons, 0 server errors")
