"""Fixtures of the security suite: a clean environment per test and one seeded stack (API +
dashboard on SQLite, served on 127.0.0.1) for the whole run; tests never change its world."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import seckit


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seckit.clean_environment(monkeypatch, tmp_path)


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[seckit.Stack]:
    directory = tmp_path_factory.mktemp("security")
    built = seckit.build_stack(f"sqlite:///{directory / 'stack.db'}")
    try:
        yield built
    finally:
        seckit.stop_stack(built)


# Without __init__.py files every conftest.py is imported as the module "conftest" (the last one
# loaded wins), and tests/test_checks.py imports helpers from tests/conftest.py by that name:
# give the name back to the root one after this file registers (tests/server/conftest.py does
# the same; whichever directories a run collects, one of them restores it).
ROOT_CONFTEST = Path(__file__).resolve().parents[1] / "conftest.py"
_root: list[object] = []


def pytest_plugin_registered(plugin: object) -> None:
    if not _root and Path(getattr(plugin, "__file__", "") or "").resolve() == ROOT_CONFTEST:
        _root.append(plugin)
    if _root and sys.modules.get("conftest") is not _root[0]:
        sys.modules["conftest"] = _root[0]  # type: ignore[assignment]
