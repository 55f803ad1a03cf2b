"""Exceptions raised by core_fuzzy: every one says what is wrong and where."""

from __future__ import annotations


class FuzzyError(Exception):
    """Base class of every core_fuzzy error."""


class SpecError(FuzzyError, ValueError):
    """A controller specification is invalid (unknown term, bad parameter, ...)."""


class FormatError(SpecError):
    """A file in an interchange format cannot be read or written.

    ``line`` is the 1-based line of the offending construct when reading, else None.
    """

    def __init__(self, message: str, *, source: str = "", line: int | None = None,
                 construct: str = "") -> None:
        self.source = source
        self.line = line
        self.construct = construct
        where = source or "input"
        if line is not None:
            where = f"{where}, line {line}"
        super().__init__(f"{where}: {message}")


class NonFiniteInputError(FuzzyError, ValueError):
    """An input to a controller was NaN or infinite."""

    def __init__(self, controller: str, variable: str, value: float) -> None:
        self.controller = controller
        self.variable = variable
        self.value = value
        super().__init__(
            f"controller {controller!r}: input {variable!r} is {value!r}; "
            "inputs must be finite numbers"
        )


class NumericalError(FuzzyError, ArithmeticError):
    """Inference produced a non-finite output from finite inputs (overflowing parameters)."""
