"""The deployment files without a Docker engine: hadolint and shellcheck find nothing, the
Dockerfile has the shape the deployment relies on, compose.yaml is valid compose-spec with
required secrets, health checks and start order, and .env.example holds no secret."""

from __future__ import annotations

import json
import re
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import deploykit as dk
import pytest
import yaml
from sqlalchemy.engine import make_url

from server.core.config import Settings

BIN = Path(sys.executable).parent
#: Variables that hold a secret, by name.
SECRET_NAME = re.compile(r"PASSWORD|SECRET|TOKEN|_KEY$")


def tool(name: str) -> str:
    path = shutil.which(name, path=str(BIN))
    assert path, f"{name} is missing from {BIN}: install the test extra (pip install -e '.[test]')"
    return path


def hadolint(dockerfile: Path, tmp_path: Path) -> list[dict]:
    """hadolint's findings, every level down to style; with the shellcheck of the test
    extra on PATH, so the RUN lines are checked as shell too."""
    config = tmp_path / "hadolint.yaml"
    config.write_text("failure-threshold: style\n")  # and no user config can relax it
    r = subprocess.run([tool("hadolint"), "--config", str(config), "--format", "json",
                        "--no-color", str(dockerfile)], capture_output=True, text=True,
                       timeout=60, env={"PATH": f"{BIN}:/usr/bin:/bin"})
    findings = json.loads(r.stdout or "[]")
    assert (r.returncode == 0) == (not findings), (r.returncode, r.stdout, r.stderr)
    return findings


# -- Dockerfile -----------------------------------------------------------------------------


def test_hadolint_finds_nothing_in_the_dockerfile(tmp_path) -> None:
    assert hadolint(dk.DOCKERFILE, tmp_path) == []


def test_hadolint_would_report_a_careless_dockerfile(tmp_path) -> None:
    bad = tmp_path / "Dockerfile"
    bad.write_text("FROM python:latest\nRUN apt-get update && apt-get install -y curl\n"
                   "RUN cd /app && pip install exotune\n")
    codes = {f["code"] for f in hadolint(bad, tmp_path)}
    assert {"DL3007", "DL3008", "DL3003", "DL3013"} <= codes


def test_shellcheck_finds_nothing_in_the_deploy_scripts() -> None:
    scripts = sorted(str(p) for p in (dk.ROOT / "deploy").glob("*.sh"))
    assert len(scripts) >= 4
    r = subprocess.run([tool("shellcheck"), "--shell=sh", "--severity=style", *scripts],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_dockerfile_is_multi_stage_slim_non_root_and_health_checked() -> None:
    _, (builder, *middle, runtime) = dk.stages()
    assert not middle
    for stage in (builder, runtime):
        assert re.fullmatch(r"python:3\.11-slim(-\w+)?", stage.base), stage.base
    # builder: the source and the wheel build; runtime: the wheels installed offline
    assert "deploy/build-wheels.sh /src /wheels" in " ".join(builder.all("RUN"))
    (install,) = [r for r in runtime.all("RUN") if "install.sh" in r]
    assert "--mount=type=bind,from=builder,source=/wheels" in install
    assert "--no-index" in (dk.ROOT / "deploy" / "install.sh").read_text()
    copied = " ".join(runtime.all("COPY"))
    assert "--from" not in copied and not re.search(r"\b(server|core_fuzzy|clinic_ui)/", copied)
    # not root, by number
    user = runtime.all("USER")[-1]
    assert re.fullmatch(r"[1-9]\d*(:[1-9]\d*)?", user), user
    assert runtime.instructions[-1].keyword in {"CMD", "ENTRYPOINT"}
    # the health check asks /healthz, the command is the start script
    (health,) = runtime.all("HEALTHCHECK")
    check = json.loads(health.split("CMD", 1)[1])
    assert check[0] == "python" and check[1].endswith("/healthcheck.py")
    assert re.search(r'"http://127\.0\.0\.1:\{[^}]+\}/healthz"',
                     (dk.ROOT / "deploy" / "healthcheck.py").read_text())
    assert json.loads(runtime.all("CMD")[-1])[-1].endswith("/start.sh")
    env = runtime.env()
    assert env["EXOTUNE_HOST"] == "0.0.0.0"  # inside the container; compose publishes it
    assert env["PATH"].startswith("/opt/exotune/bin:")


def test_the_start_script_migrates_then_becomes_the_server() -> None:
    start = (dk.ROOT / "deploy" / "start.sh").read_text()
    prestart = (dk.ROOT / "deploy" / "prestart.sh").read_text()
    assert re.search(r"prestart\.sh.*\n(.*\n)*exec exotune serve", start)
    assert prestart.index("exotune db wait") < prestart.index("exotune db upgrade")
    for text in (start, prestart):
        assert "set -eu" in text  # a failed step stops the start


def test_the_build_context_is_only_what_the_image_needs() -> None:
    context = dk.build_context()
    assert "pyproject.toml" in context and "server/app.py" in context
    assert "deploy/start.sh" in context
    for f in context:
        top = f.split("/")[0]
        assert top in {"pyproject.toml", "README.md", "core_fuzzy", "sim_device", "server",
                       "clinic_ui", "deploy"}, f
        assert "__pycache__" not in f and not f.endswith((".pyc", ".nbi", ".nbc")), f
    # every COPY source of the Dockerfile is in it
    _, stages = dk.stages()
    for stage in stages:
        for args in stage.all("COPY"):
            for src in args.split()[:-1]:
                assert any(f == src.rstrip("/") or f.startswith(src.rstrip("/") + "/")
                           for f in context), src


def test_the_dockerignore_matcher_keeps_secrets_out(tmp_path) -> None:
    """The matcher above, on a context with the files that must never reach an image."""
    for name in (".env", "exotune.db", ".venv/bin/python", "server/x.py",
                 "server/__pycache__/x.cpython-311.pyc", ".git/config", "deploy/start.sh"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x")
    shutil.copyfile(dk.ROOT / ".dockerignore", tmp_path / ".dockerignore")
    assert dk.build_context(tmp_path) == ["deploy/start.sh", "server/x.py"]


# -- compose.yaml ---------------------------------------------------------------------------


def check_jsonschema(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec",
                           str(path)], capture_output=True, text=True, timeout=60)


def test_compose_yaml_is_valid_compose_spec() -> None:
    r = check_jsonschema(dk.COMPOSE)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_schema_check_rejects_a_wrong_compose_file(tmp_path) -> None:
    doc = yaml.safe_load(dk.COMPOSE.read_text())
    doc["services"]["app"]["depends_on"]["db"]["condition"] = "healthy"  # not a condition
    bad = tmp_path / "compose.yaml"
    bad.write_text(yaml.safe_dump(doc))
    assert check_jsonschema(bad).returncode != 0


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(dk.COMPOSE.read_text())


def test_every_secret_is_required_and_has_no_default(compose) -> None:
    refs = dk.references(compose)
    secret = [r for r in refs if SECRET_NAME.search(r.name)]
    assert {r.name for r in secret} >= {"POSTGRES_PASSWORD", "EXOTUNE_SECRET_KEY",
                                        "EXOTUNE_ADMIN_PASSWORD"}
    for r in secret:
        assert r.op == ":?" and r.arg.strip(), f"${{{r.name}}} must be ${{{r.name}:?message}}"
    app = compose["services"]["app"]["environment"]
    db = compose["services"]["db"]["environment"]
    for value in (app["EXOTUNE_SECRET_KEY"], app["EXOTUNE_ADMIN_PASSWORD"],
                  db["POSTGRES_PASSWORD"]):
        assert re.fullmatch(r"\$\{\w+:\?[^}]+\}", value), value
    assert "${POSTGRES_PASSWORD:?" in app["EXOTUNE_DATABASE_URL"]


def full_env() -> dict[str, str]:
    return {"POSTGRES_PASSWORD": secrets.token_urlsafe(24),
            "EXOTUNE_SECRET_KEY": secrets.token_urlsafe(48),
            "EXOTUNE_ADMIN_EMAIL": "ops@clinic.example",
            "EXOTUNE_ADMIN_PASSWORD": secrets.token_urlsafe(16)}


def test_compose_refuses_each_missing_secret_and_resolves_a_complete_env(compose,
                                                                         monkeypatch) -> None:
    env = full_env()
    for name in env:
        for missing in ({k: v for k, v in env.items() if k != name}, {**env, name: ""}):
            with pytest.raises(dk.MissingVariable, match=name):
                dk.interpolate(compose, missing)
    resolved = dk.interpolate(compose, env)
    app = resolved["services"]["app"]
    url = make_url(app["environment"]["EXOTUNE_DATABASE_URL"])
    assert url.password == env["POSTGRES_PASSWORD"] == resolved["services"]["db"][
        "environment"]["POSTGRES_PASSWORD"]
    assert url.host == "db" and url.username == resolved["services"]["db"]["environment"][
        "POSTGRES_USER"] and url.database == resolved["services"]["db"]["environment"][
        "POSTGRES_DB"]
    # what the app's settings make of that environment: accepted as it is
    for k, v in app["environment"].items():
        monkeypatch.setenv(k, str(v))
    settings = Settings()
    assert not settings.embedded and settings.create_demo is False
    # ... and a weak secret is refused outside development
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", "changeme")
    with pytest.raises(ValueError, match="too weak"):
        Settings()


def test_the_app_is_published_on_loopback_by_default(compose) -> None:
    resolved = dk.interpolate(compose, full_env())
    ports = resolved["services"]["app"]["ports"]
    assert ports == ["127.0.0.1:8000:8000"]
    assert "ports" not in resolved["services"]["db"]
    moved = dk.interpolate(compose, {**full_env(), "EXOTUNE_PUBLISH_PORT": "9000"})
    assert moved["services"]["app"]["ports"] == ["127.0.0.1:9000:8000"]


def test_the_app_starts_after_a_healthy_database_on_a_named_volume(compose) -> None:
    db, app = compose["services"]["db"], compose["services"]["app"]
    assert app["depends_on"]["db"]["condition"] == "service_healthy"
    test = db["healthcheck"]["test"]
    assert test[0] in {"CMD", "CMD-SHELL"} and "pg_isready" in " ".join(test)
    assert all(k in db["healthcheck"] for k in ("interval", "timeout", "retries"))
    (volume,) = db["volumes"]
    name, target = volume.split(":")[:2]
    assert target == "/var/lib/postgresql/data" and name in compose["volumes"]
    assert not name.startswith((".", "/"))  # named, not a bind mount
    assert db["image"].startswith("postgres:15")
    for service in (db, app):
        assert service["restart"] in {"unless-stopped", "always"}
    assert app["build"] == "." and (dk.ROOT / "Dockerfile").exists()


def test_env_example_has_placeholders_only_and_says_how_to_generate(compose) -> None:
    example = dk.read_env_file(dk.ENV_EXAMPLE)
    required = {r.name for r in dk.references(compose) if r.op == ":?"}
    assert required <= set(example), required - set(example)
    for name in required:
        assert example[name] == "", f"{name} has a value in .env.example"
    # as it is, compose refuses it
    with pytest.raises(dk.MissingVariable):
        dk.interpolate(compose, example)
    text = dk.ENV_EXAMPLE.read_text()
    (command,) = re.findall(r"python3 -c '([^']+)'", text)
    generated = subprocess.run([sys.executable, "-c", command], capture_output=True,
                               text=True, timeout=30, check=True).stdout.strip()
    assert len(generated) >= 32
    Settings(database_url="postgresql+psycopg://u:p@db/x", secret_key=generated)  # accepted
    assert "openssl rand" in text
