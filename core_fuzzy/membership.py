"""Membership functions: validated parameter models and their vectorized evaluation.

The equations themselves live once, in ``kernels.py``; these models only hold and check the
parameters, pack them for the kernels and name them for the interchange formats.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict, model_validator

from core_fuzzy import kernels

#: A finite float that refuses booleans and strings (no silent coercion of ``false`` to 0.0).
Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Positive = Annotated[float, Strict(), Field(allow_inf_nan=False, gt=0.0)]


def _not_underflowing(v: float) -> float:
    if v < 1e-150:
        raise ValueError(f"{v!r} is too small: spreads below 1e-150 underflow when squared")
    return v


#: Spreads are squared or divided by: below 1e-150 that underflows to zero.
Spread = Annotated[Positive, AfterValidator(_not_underflowing)]

MAX_POINTS = kernels.MAX_POINTS


class _MF(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def params(self) -> list[float]:
        """The parameters in kernel order."""
        raise NotImplementedError

    @property
    def code(self) -> int:
        return kernels.MF_CODES[self.kind]  # type: ignore[attr-defined]

    @property
    def location(self) -> float:
        """A representative x used to order terms along their input (the peak or its middle)."""
        raise NotImplementedError

    def breakpoints(self) -> list[float]:
        """x values where the shape changes character (feet, shoulders, flanks): where gaps
        between terms begin and end, searched first by the completeness check."""
        raise NotImplementedError

    def __call__(self, x: np.ndarray | float) -> np.ndarray:
        """Membership degree of ``x`` (any shape); NaN in gives NaN out."""
        arr = np.asarray(x, dtype=np.float64)
        out = np.empty(arr.size, dtype=np.float64)
        kernels.mf_eval_array(self.code, np.asarray(self.params(), dtype=np.float64),
                              np.ascontiguousarray(arr.ravel()), out)
        return out.reshape(arr.shape)


class Gaussian(_MF):
    """``exp(-(x - center)^2 / (2 sigma^2))`` (the paper's membership functions)."""

    kind: Literal["gaussian"] = "gaussian"
    center: Finite
    sigma: Spread

    def params(self) -> list[float]:
        return [self.center, self.sigma]

    def breakpoints(self) -> list[float]:
        return [self.center + k * self.sigma for k in (-3, -2, -1, 0, 1, 2, 3)]

    @property
    def location(self) -> float:
        return self.center


class Triangular(_MF):
    """Triangle with feet ``a``, ``c`` and peak ``b`` (MATLAB trimf, fuzzylite Triangle)."""

    kind: Literal["triangular"] = "triangular"
    a: Finite
    b: Finite
    c: Finite

    @model_validator(mode="after")
    def _ordered(self) -> Triangular:
        if not (self.a <= self.b <= self.c) or self.a == self.c:
            raise ValueError(
                f"triangular needs a <= b <= c and a < c, got a={self.a}, b={self.b}, c={self.c}")
        return self

    def params(self) -> list[float]:
        return [self.a, self.b, self.c]

    def breakpoints(self) -> list[float]:
        return [self.a, self.b, self.c]

    @property
    def location(self) -> float:
        return self.b


class Trapezoidal(_MF):
    """Trapezoid with feet ``a``, ``d`` and shoulders ``b``, ``c`` (MATLAB trapmf)."""

    kind: Literal["trapezoidal"] = "trapezoidal"
    a: Finite
    b: Finite
    c: Finite
    d: Finite

    @model_validator(mode="after")
    def _ordered(self) -> Trapezoidal:
        if not (self.a <= self.b <= self.c <= self.d) or self.a == self.d:
            raise ValueError(
                "trapezoidal needs a <= b <= c <= d and a < d, got "
                f"a={self.a}, b={self.b}, c={self.c}, d={self.d}")
        return self

    def params(self) -> list[float]:
        return [self.a, self.b, self.c, self.d]

    def breakpoints(self) -> list[float]:
        return [self.a, self.b, self.c, self.d]

    @property
    def location(self) -> float:
        return 0.5 * (self.b + self.c)


class Bell(_MF):
    """Generalized bell ``1 / (1 + |(x - center) / width|^(2 slope))`` (MATLAB gbellmf)."""

    kind: Literal["bell"] = "bell"
    center: Finite
    width: Spread
    slope: Positive

    def params(self) -> list[float]:
        return [self.center, self.width, self.slope]

    def breakpoints(self) -> list[float]:
        return [self.center + k * self.width for k in (-2, -1, 0, 1, 2)]

    @property
    def location(self) -> float:
        return self.center


class Sigmoid(_MF):
    """``1 / (1 + exp(-slope (x - center)))`` (MATLAB sigmf, fuzzylite Sigmoid)."""

    kind: Literal["sigmoid"] = "sigmoid"
    center: Finite
    slope: Finite

    def params(self) -> list[float]:
        return [self.center, self.slope]

    def breakpoints(self) -> list[float]:
        if self.slope == 0:
            return [self.center]
        return [self.center + k / abs(self.slope) for k in (-4, -2, 0, 2, 4)]

    @property
    def location(self) -> float:
        return self.center


class Gaussian2(_MF):
    """Two-sided Gaussian: left flank for x < left_center, right flank for x > right_center,
    1 in between (MATLAB gauss2mf, fuzzylite GaussianProduct)."""

    kind: Literal["gaussian2"] = "gaussian2"
    left_center: Finite
    left_sigma: Spread
    right_center: Finite
    right_sigma: Spread

    def params(self) -> list[float]:
        return [self.left_center, self.left_sigma, self.right_center, self.right_sigma]

    def breakpoints(self) -> list[float]:
        return [self.left_center - 2 * self.left_sigma, self.left_center - self.left_sigma,
                self.left_center, self.right_center, self.right_center + self.right_sigma,
                self.right_center + 2 * self.right_sigma]

    @property
    def location(self) -> float:
        return 0.5 * (self.left_center + self.right_center)


class PiecewiseLinear(_MF):
    """Linear interpolation through points ``(x, y)``, constant beyond the end points
    (IEC 61131-7 FCL point lists, fuzzylite Discrete)."""

    kind: Literal["piecewise"] = "piecewise"
    points: list[tuple[Finite, Finite]] = Field(min_length=2, max_length=MAX_POINTS)

    @model_validator(mode="after")
    def _valid(self) -> PiecewiseLinear:
        xs = [p[0] for p in self.points]
        for i in range(1, len(xs)):
            if xs[i] <= xs[i - 1]:
                raise ValueError(
                    f"piecewise points need strictly increasing x, but point {i + 1} has "
                    f"x={xs[i]} after x={xs[i - 1]}")
        for i, (_, y) in enumerate(self.points):
            if not 0.0 <= y <= 1.0:
                raise ValueError(f"piecewise point {i + 1} has membership {y}, outside [0, 1]")
        return self

    def params(self) -> list[float]:
        flat: list[float] = [float(len(self.points))]
        for x, y in self.points:
            flat += [x, y]
        return flat

    def breakpoints(self) -> list[float]:
        return [x for x, _ in self.points]

    @property
    def location(self) -> float:
        top = max(y for _, y in self.points)
        peak = [x for x, y in self.points if y == top]
        return 0.5 * (peak[0] + peak[-1])


MembershipFunction = Annotated[
    Gaussian | Triangular | Trapezoidal | Bell | Sigmoid | Gaussian2 | PiecewiseLinear,
    Field(discriminator="kind"),
]
