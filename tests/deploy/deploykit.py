"""Helpers for the deployment tests: the Dockerfile read into stages, its build context as
.dockerignore makes it, the image's paths mapped onto a scratch directory, and compose's
variable interpolation.

Imported as ``deploykit`` (pytest puts tests/deploy on sys.path); not a conftest, so it cannot
shadow tests/conftest.py.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "compose.yaml"
ENV_EXAMPLE = ROOT / ".env.example"


# -- the Dockerfile ---------------------------------------------------------------------------


@dataclass
class Instruction:
    keyword: str
    args: str


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[str]:
        return [i.args for i in self.instructions if i.keyword == keyword]

    def env(self) -> dict[str, str]:
        """The stage's ENV, in the ``KEY=value ...`` form this Dockerfile uses."""
        out: dict[str, str] = {}
        for args in self.all("ENV"):
            for word in shlex.split(args):
                key, _, value = word.partition("=")
                out[key] = value
        return out


def instructions(path: Path = DOCKERFILE) -> list[Instruction]:
    """The instructions, continuation lines joined and comment lines dropped (as Docker
    does, also inside a continued instruction)."""
    out, pending = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            pending += line[:-1].strip() + " "
            continue
        line, pending = pending + line, ""
        keyword, _, args = line.partition(" ")
        out.append(Instruction(keyword.upper(), args.strip()))
    assert not pending, "the Dockerfile ends inside a continued instruction"
    return out


def stages(path: Path = DOCKERFILE) -> tuple[dict[str, str], list[Stage]]:
    """(the global ARG defaults, the build stages in order)."""
    args: dict[str, str] = {}
    found: list[Stage] = []
    for ins in instructions(path):
        if ins.keyword == "FROM":
            words = ins.args.split()
            base = re.sub(r"\$\{(\w+)\}", lambda m: args.get(m.group(1), m.group(0)), words[0])
            name = words[2] if len(words) == 3 and words[1].upper() == "AS" else None
            found.append(Stage(base, name))
        elif not found and ins.keyword == "ARG":
            key, _, value = ins.args.partition("=")
            args[key] = value
        else:
            assert found, f"{ins.keyword} before the first FROM"
            found[-1].instructions.append(ins)
    return args, found


def run_command(args: str) -> str:
    """A RUN's shell command without its BuildKit flags (--mount=...)."""
    words = args.split(" ")
    while words and words[0].startswith("--"):
        words.pop(0)
    return " ".join(words)


# -- the build context ----------------------------------------------------------------------


def _pattern(p: str) -> re.Pattern[str]:
    p = p.strip().strip("/")
    out, i = "", 0
    while i < len(p):
        if p.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif p.startswith("**", i):
            out, i = out + ".*", i + 2
        elif p[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif p[i] == "?":
            out, i = out + "[^/]", i + 1
        elif p[i] == "[":
            j = p.index("]", i)
            out, i = out + p[i:j + 1], j + 1
        else:
            out, i = out + re.escape(p[i]), i + 1
    return re.compile(out)


def ignore_rules(path: Path) -> list[tuple[bool, re.Pattern[str], str]]:
    """(is an exception, pattern, its text) for each .dockerignore line, in order."""
    rules = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        text = line[1:].strip() if negate else line
        rules.append((negate, _pattern(text), text.strip("/")))
    return rules


def ignored(rel: str, rules: list[tuple[bool, re.Pattern[str], str]]) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parent
    directories decides; a ``!`` pattern takes the path back in."""
    parts = rel.split("/")
    prefixes = ["/".join(parts[:k]) for k in range(1, len(parts) + 1)]
    result = False
    for negate, pattern, _ in rules:
        if any(pattern.fullmatch(p) for p in prefixes):
            result = not negate
    return result


def build_context(root: Path = ROOT) -> list[str]:
    """The files docker would send as the build context of ``root``, relative paths."""
    rules = ignore_rules(root / ".dockerignore")
    exceptions = [text for negate, _, text in rules if negate]
    files = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel_dir = os.path.relpath(dirpath, root)
        rel_dir = "" if rel_dir == "." else rel_dir + "/"
        # Do not walk into an ignored directory that no exception reaches into (.venv, .git).
        dirnames[:] = sorted(
            d for d in dirnames
            if not ignored(rel_dir + d, rules)
            or any(e.startswith(rel_dir + d + "/") for e in exceptions))
        files += [rel_dir + f for f in sorted(filenames) if not ignored(rel_dir + f, rules)]
    return files


def copy_into(context: list[str], sources: list[str], dest: Path, root: Path = ROOT) -> None:
    """A COPY of ``sources`` (paths in the context) to ``dest``, as Docker does it: a
    directory's contents go into ``dest``, a file into it (``dest`` ends in /)."""
    dest.mkdir(parents=True, exist_ok=True)
    for src in sources:
        src = src.rstrip("/")
        inside = [f for f in context if f == src or f.startswith(src + "/")]
        assert inside, f"COPY {src}: nothing of it is in the build context"
        for f in inside:
            target = dest / (Path(f).name if f == src else os.path.relpath(f, src))
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / f, target)


# -- the image's paths on this machine ------------------------------------------------------


class PathMap:
    """Maps the absolute paths the image uses (/src, /opt/exotune, ...) onto directories
    under a scratch directory, so that the image's own commands run here."""

    def __init__(self, scratch: Path, paths: list[str]) -> None:
        self.map = {p: scratch / p.strip("/").replace("/", "_") for p in paths}
        # longest first, so /opt/exotune-deploy is not read as /opt/exotune + "-deploy"
        self._re = re.compile("|".join(
            rf"(?<![\w/.-]){re.escape(p)}(?![\w.-])" for p in sorted(self.map, key=len,
                                                                      reverse=True)))

    def __call__(self, text: str) -> str:
        return self._re.sub(lambda m: str(self.map[m.group(0)]), text)

    def __getitem__(self, path: str) -> Path:
        return self.map[path]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- compose --------------------------------------------------------------------------------

VAR = re.compile(r"\$(?:\$|\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?])?(?P<arg>[^}]*)\}"
                 r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))")


@dataclass(frozen=True)
class Reference:
    name: str
    op: str | None  # None (plain), "-", ":-", "?", ":?"
    arg: str


def references(value: Any) -> list[Reference]:
    """Every ``${...}`` (and ``$NAME``) in a loaded YAML document."""
    if isinstance(value, dict):
        return [r for k, v in value.items() for r in references(k) + references(v)]
    if isinstance(value, list):
        return [r for v in value for r in references(v)]
    if not isinstance(value, str):
        return []
    out = []
    for m in VAR.finditer(value):
        if m.group(0) == "$$":
            continue
        name = m.group("name") or m.group("bare")
        out.append(Reference(name, m.group("op"), m.group("arg") or ""))
    return out


class MissingVariable(ValueError):
    pass


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's interpolation: ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``,
    ``${VAR:?error}``, ``${VAR?error}``, ``$$``. An unmet ``?`` raises MissingVariable."""
    if isinstance(value, dict):
        return {interpolate(k, env): interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def one(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name, op, arg = m.group("name") or m.group("bare"), m.group("op"), m.group("arg")
        have = env.get(name)
        unset_or_empty = not have
        if op in (":-", "-"):
            return arg if (unset_or_empty if op == ":-" else have is None) else have
        if op in (":?", "?"):
            if unset_or_empty if op == ":?" else have is None:
                raise MissingVariable(f"{name}: {arg}")
            return have or ""
        return have or ""

    return VAR.sub(one, value)


def read_env_file(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            out[key.strip()] = value.strip()
    return out
