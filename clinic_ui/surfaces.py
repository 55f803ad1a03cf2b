"""A controller's control surface as a coloured triangle mesh for the 3D scene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from core_fuzzy.engine import compile_spec
from core_fuzzy.plots import surface_grid
from core_fuzzy.spec import ControllerSpec

#: Samples per axis; 41 x 41 keeps a redraw well under a frame's time.
GRID = 41
#: The surface spans a unit square; the output range maps to this height.
HEIGHT = 0.6


@dataclass(frozen=True)
class Surface:
    mesh: trimesh.Trimesh
    z_min: float
    z_max: float
    z_mean: float

    def summary(self) -> str:
        return (f"δ from {self.z_min:+.2f} to {self.z_max:+.2f}, "
                f"mean {self.z_mean:+.3f} over the input ranges")


def _colors(t: np.ndarray) -> np.ndarray:
    """Blue (decrease) through near-white (no change) to red (increase), RGBA uint8."""
    blue, white, red = (np.array(c, float) for c in ((59, 76, 192), (236, 236, 236),
                                                      (180, 4, 38)))
    t = np.clip(t, 0.0, 1.0)[:, None]
    rgb = np.where(t < 0.5, blue + (white - blue) * (t / 0.5),
                   white + (red - white) * ((t - 0.5) / 0.5))
    return np.hstack([rgb, np.full((len(t), 1), 255.0)]).astype(np.uint8)


def surface(spec: ControllerSpec, n: int = GRID) -> Surface:
    """The surface over the first two inputs, in scene units: x and y in [0, 1] along the
    inputs' ranges, z in [0, HEIGHT] along the output's range."""
    X, Y, Z = surface_grid(compile_spec(spec), n=n)
    (x0, x1), (y0, y1) = spec.inputs[0].range, spec.inputs[1].range
    lo, hi = spec.output.range
    u, v = (X - x0) / (x1 - x0), (Y - y0) / (y1 - y0)
    w = (np.clip(Z, lo, hi) - lo) / (hi - lo)
    vertices = np.column_stack([u.ravel(), v.ravel(), HEIGHT * w.ravel()])
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=_colors(w.ravel()),
                           process=False)
    return Surface(mesh, float(Z.min()), float(Z.max()), float(Z.mean()))


def scene_point(spec: ControllerSpec, x1: float, x2: float, y: float) -> tuple[float, float,
                                                                              float]:
    """Where an operating point (the first two inputs and the output there) sits on
    ``surface(spec)``, in the same unit-square scene coordinates; inputs and output are
    clipped to their ranges, as the controller clips them."""
    (a0, a1), (b0, b1) = spec.inputs[0].range, spec.inputs[1].range
    lo, hi = spec.output.range

    def unit(v: float, v0: float, v1: float) -> float:
        return (min(max(v, v0), v1) - v0) / (v1 - v0)

    return unit(x1, a0, a1), unit(x2, b0, b1), HEIGHT * unit(y, lo, hi)
