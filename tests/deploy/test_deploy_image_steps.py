"""The image's own build, install, prestart and start commands, read from the Dockerfile and
run here in a clean virtual environment against the real PostgreSQL (no Docker engine on
these machines): the server comes up migrated, ready and healthy on 127.0.0.1, and with the
database unreachable the start fails in bounded time, naming the host and not the password.

The cost is the clean install (the wheels from PyPI, then an offline install): each step's
time is printed (pytest -s) and bounded."""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import deploykit as dk
import httpx
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from server.core.migrate import head

PG_ENV = "EXOTUNE_TEST_POSTGRES_URL"
PG_URL = os.environ.get(PG_ENV, "").strip()
#: The image's paths, mapped here onto a scratch directory.
IMAGE_PATHS = ["/src", "/wheels", "/opt/exotune-deploy", "/opt/exotune", "/var/lib/exotune",
               "/var/cache/exotune"]
BUILD_S, INSTALL_S, READY_S, STOP_S = 300, 300, 90, 20
ADMIN_PASSWORD = "first admin " + secrets.token_hex(6)


class Image:
    """The image's stages, replayed under ``scratch``."""

    def __init__(self, scratch: Path) -> None:
        self.scratch = scratch
        _, (self.builder, self.runtime) = dk.stages()
        self.paths = dk.PathMap(scratch, IMAGE_PATHS)
        # The base image's PATH: the interpreter exotune is installed with, and the system.
        self.base_path = f"{Path(sys.base_prefix) / 'bin'}:/usr/bin:/bin"
        self.timings: dict[str, float] = {}

    def shell_env(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        # The machine's pip settings (its configuration files under HOME, proxies, local
        # mirrors: like pip's cache, they only change where the same wheels come from) but
        # nothing of this test run's venv.
        env = {k: v for k, v in os.environ.items()
               if not k.startswith("EXOTUNE_") and k not in {"VIRTUAL_ENV", "PYTHONPATH"}}
        env.update(PATH=self.base_path)
        env.update(extra or {})
        return env

    def _copy(self, stage: dk.Stage, workdir: Path, context: list[str]) -> None:
        for args in stage.all("COPY"):
            *sources, dest = args.split()
            target = Path(self.paths(dest)) if dest.startswith("/") else workdir / dest
            dk.copy_into(context, sources, target)

    def _run(self, step: str, command: str, cwd: Path, env: dict[str, str],
             timeout: float) -> str:
        start = time.monotonic()
        r = subprocess.run(["sh", "-c", self.paths(command)], cwd=cwd, env=env,
                           capture_output=True, text=True, timeout=timeout)
        self.timings[step] = time.monotonic() - start
        assert r.returncode == 0, f"{step}: {command}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
        return r.stdout

    def build(self) -> None:
        """The builder stage (COPY the source, RUN the wheel build), then the runtime
        stage's COPY and RUN steps, in the Dockerfile's order."""
        context = dk.build_context()
        workdir = Path(self.paths(self.builder.all("WORKDIR")[-1]))
        self._copy(self.builder, workdir, context)
        (build,) = self.builder.all("RUN")
        out = self._run("build wheels", dk.run_command(build), workdir,
                        self.shell_env(self.builder.env()), BUILD_S)
        # Only exotune itself is built from source: the slim builder has no compiler, so a
        # dependency without a wheel for it would fail there (and build here, with gcc).
        built = re.findall(r"Building wheels? for collected packages: (.*)", out)
        assert built == ["exotune"], built
        runtime_env = self.shell_env(self.image_env())
        for ins in self.runtime.instructions:
            if ins.keyword == "COPY":
                *sources, dest = ins.args.split()
                dk.copy_into(context, sources, Path(self.paths(dest)))
            elif ins.keyword == "RUN":
                command = dk.run_command(ins.args)
                if command.startswith(("groupadd", "useradd")):
                    # the image's account and directories: made by root in the image; here
                    # the directories only
                    for path in ("/var/lib/exotune", "/var/cache/exotune"):
                        self.paths[path].mkdir(parents=True, exist_ok=True)
                    continue
                self._run("install", command, self.scratch, runtime_env, INSTALL_S)

    def image_env(self) -> dict[str, str]:
        """The runtime stage's ENV, its paths mapped here and PATH on the base's."""
        env = {k: self.paths(v) for k, v in self.runtime.env().items()}
        env["PATH"] = env["PATH"].replace("$PATH", self.base_path)
        return env

    def command(self, instruction: str) -> list[str]:
        """An exec-form CMD or HEALTHCHECK CMD of the runtime stage, paths mapped."""
        args = self.runtime.all(instruction)[-1]
        if instruction == "HEALTHCHECK":
            args = args.split("CMD", 1)[1]
        return [self.paths(a) for a in json.loads(args)]


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Image:
    img = Image(tmp_path_factory.mktemp("image"))
    img.build()
    venv = img.paths["/opt/exotune"]
    assert (venv / "bin" / "exotune").exists()
    # runtime dependencies only: no test tool came along
    r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "list", "--format=json"],
                       capture_output=True, text=True, timeout=60, check=True)
    names = {p["name"].lower() for p in json.loads(r.stdout)}
    assert "exotune" in names and not names & {"pytest", "hypothesis", "ruff", "schemathesis"}
    print(f"\nclean install: {', '.join(f'{k} {v:.1f} s' for k, v in img.timings.items())}")
    return img


@pytest.fixture
def pg_schema() -> str:
    """A schema of its own in the test database, dropped afterwards; its URL."""
    if not PG_URL:
        pytest.skip(f"{PG_ENV} is not set (scripts/ci_postgres.sh prints one)")
    schema = f"deploy_{os.getpid()}_{secrets.token_hex(3)}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    url = make_url(PG_URL).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
        admin.dispose()


def stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGTERM)  # what `docker stop` sends
    try:
        return proc.wait(STOP_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
        raise AssertionError(f"the server did not stop within {STOP_S} s of SIGTERM") from None


def test_the_image_commands_serve_migrated_ready_and_healthy(image, pg_schema,
                                                             tmp_path) -> None:
    port = dk.free_port()
    secret_key = secrets.token_urlsafe(48)
    env = image.shell_env({
        **image.image_env(),
        # what compose.yaml gives the container, on this machine's PostgreSQL
        "EXOTUNE_DATABASE_URL": pg_schema, "EXOTUNE_SECRET_KEY": secret_key,
        "EXOTUNE_ADMIN_EMAIL": "ops@clinic.example", "EXOTUNE_ADMIN_PASSWORD": ADMIN_PASSWORD,
        "EXOTUNE_CREATE_DEMO": "false",
        # loopback only here (the image binds 0.0.0.0 inside its own network namespace)
        "EXOTUNE_HOST": "127.0.0.1", "EXOTUNE_PORT": str(port)})
    log_path = tmp_path / "server.log"
    start = time.monotonic()
    with log_path.open("w") as log:
        proc = subprocess.Popen(image.command("CMD"), cwd=image.paths["/var/lib/exotune"],
                                env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as http:
            while True:
                assert proc.poll() is None, log_path.read_text()
                assert time.monotonic() - start < READY_S, "not ready in time:\n" + \
                    log_path.read_text()
                try:
                    ready = http.get("/readyz")
                    if ready.status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            image.timings["start until ready"] = time.monotonic() - start
            assert ready.json() == {"status": "ready"}
            assert http.get("/healthz").status_code == 200
            # the image's HEALTHCHECK command, as Docker runs it in the container
            health = subprocess.run(image.command("HEALTHCHECK"), env=env, timeout=30)
            assert health.returncode == 0
            # the first admin from the environment logs in
            r = http.post("/api/v1/auth/login", data={"username": "ops@clinic.example",
                                                      "password": ADMIN_PASSWORD})
            assert r.status_code == 200, r.text
        # `exec`: the start script's process is now the server itself
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")
        assert any(part.endswith(b"exotune") for part in cmdline) and b"serve" in cmdline
    finally:
        code = stop(proc) if proc.poll() is None else proc.returncode
    print(f"\nstart until ready: {image.timings['start until ready']:.1f} s")
    out = log_path.read_text()
    # a graceful stop: uvicorn finishes its shutdown, then dies of the signal it got (as
    # Docker expects: 143)
    assert code in (0, -signal.SIGTERM), out
    assert "Application shutdown complete" in out
    assert f"empty -> {head()}" in out  # the prestart migrated the new database
    assert "created admin account ops@clinic.example" in out
    password = make_url(pg_schema).password
    for leaked in (ADMIN_PASSWORD, secret_key, f":{password}@"):
        assert leaked not in out
    # and now that it has stopped, the health check says so
    health = subprocess.run(image.command("HEALTHCHECK"), env=env, capture_output=True,
                            text=True, timeout=30)
    assert health.returncode == 1 and "unhealthy" in health.stderr


def test_with_the_database_unreachable_the_start_fails_in_bounded_time(image,
                                                                      tmp_path) -> None:
    closed = dk.free_port()  # bound and released: nothing listens there
    port = dk.free_port()
    password = "pw-" + secrets.token_hex(8)
    env = image.shell_env({
        **image.image_env(),
        "EXOTUNE_DATABASE_URL": f"postgresql+psycopg://exotune:{password}@127.0.0.1:{closed}/"
                                "exotune",
        "EXOTUNE_SECRET_KEY": secrets.token_urlsafe(48), "EXOTUNE_DB_WAIT_TIMEOUT": "3",
        "EXOTUNE_HOST": "127.0.0.1", "EXOTUNE_PORT": str(port)})
    start = time.monotonic()
    r = subprocess.run(image.command("CMD"), cwd=image.paths["/var/lib/exotune"], env=env,
                       capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - start
    assert r.returncode != 0
    assert f"127.0.0.1:{closed} did not accept a connection within 3 s" in r.stderr, r.stderr
    assert password not in r.stdout + r.stderr
    assert "exotune serve" not in r.stdout and "Uvicorn running" not in r.stdout + r.stderr
    assert elapsed < 3 + 20, elapsed  # the timeout, plus two interpreter start-ups
    print(f"\nunreachable database: start failed after {elapsed:.1f} s")
