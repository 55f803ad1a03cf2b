"""Interchange formats: read and write controller specs as .fis, .fcl, .fll and .json files.

Each format is one module (``fis``, ``fcl``, ``fll``, ``jsonspec``) with ``loads(text, source)``
and ``dumps(spec)``; this package picks the module from a file's extension. Every reading
problem raises ``core_fuzzy.errors.FormatError`` naming the file, the line and the construct;
a spec the target format cannot express raises FormatError on writing, saying what and which
format can.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from core_fuzzy.errors import FormatError
from core_fuzzy.formats import fcl, fis, fll, jsonspec
from core_fuzzy.spec import ControllerSpec

#: File extension -> the module that reads and writes it.
FORMATS: dict[str, ModuleType] = {
    fis.EXTENSION: fis,
    fcl.EXTENSION: fcl,
    fll.EXTENSION: fll,
    jsonspec.EXTENSION: jsonspec,
}

__all__ = ["FORMATS", "dumps", "format_of", "loads", "read", "write"]


def _unknown(what: str, source: str) -> FormatError:
    return FormatError(f"unknown format {what}: exotune reads and writes {', '.join(FORMATS)}",
                       source=source, construct="extension")


def format_of(fmt: str) -> ModuleType:
    """The format module for an extension, with or without its dot (``"fis"``, ``".FIS"``)."""
    key = "." + fmt.strip().lower().lstrip(".")
    if key not in FORMATS:
        raise _unknown(f"{key!r}", fmt)
    return FORMATS[key]


def _format_of_path(path: Path) -> ModuleType:
    if not path.suffix:
        raise _unknown(f"for {path.name!r} (no extension)", str(path))
    key = path.suffix.lower()
    if key not in FORMATS:
        raise _unknown(f"extension {key!r}", str(path))
    return FORMATS[key]


def loads(text: str, fmt: str, source: str = "<string>") -> ControllerSpec:
    """The spec in ``text`` written in format ``fmt`` (an extension such as ``"fis"``)."""
    return format_of(fmt).loads(text, source=source)


def dumps(spec: ControllerSpec, fmt: str) -> str:
    """``spec`` as text in format ``fmt``; FormatError if the format cannot express it."""
    return format_of(fmt).dumps(spec)


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")  # MATLAB on Windows writes the system code page


def read(path: str | Path) -> ControllerSpec:
    """The spec in the file at ``path``, in the format its extension names."""
    p = Path(path)
    module = _format_of_path(p)
    return module.loads(_decode(p.read_bytes()), source=str(p))


def write(spec: ControllerSpec, path: str | Path) -> None:
    """Write ``spec`` to ``path`` in the format its extension names (nothing is written when
    the format cannot express the spec)."""
    p = Path(path)
    text = _format_of_path(p).dumps(spec)
    p.write_text(text, encoding="utf-8", newline="\n")
