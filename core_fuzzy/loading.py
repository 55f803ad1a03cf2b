"""``load(source)``: a controller from a preset name, a spec or a file in any known format."""

from __future__ import annotations

from pathlib import Path

from core_fuzzy.engine import Controller, compile_spec
from core_fuzzy.presets import PRESETS, preset
from core_fuzzy.spec import ControllerSpec

PRESET_PREFIX = "preset:"


def load_spec(source: str | Path | ControllerSpec) -> ControllerSpec:
    """The spec named by ``source``: ``"preset:f_Ed"``, a path (.fis, .fcl, .fll, .json), or a
    spec (returned as is)."""
    if isinstance(source, ControllerSpec):
        return source
    text = str(source)
    if text.startswith(PRESET_PREFIX):
        name = text[len(PRESET_PREFIX):]
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; presets are "
                             + ", ".join(PRESET_PREFIX + p for p in PRESETS))
        return preset(name)
    from core_fuzzy import formats  # formats import this package's models

    return formats.read(Path(text))


def load(source: str | Path | ControllerSpec) -> Controller:
    """A compiled controller for ``source`` (see ``load_spec``)."""
    return compile_spec(load_spec(source))
