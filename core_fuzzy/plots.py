"""Figures of a controller: membership functions (the paper's Fig. 2) and control surface
(Fig. 3), drawn with matplotlib from the same kernels that run the controller."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core_fuzzy.engine import Controller


def _pyplot():  # noqa: ANN202 - matplotlib's module type
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_memberships(controller: Controller, path: Path) -> Path:
    """One panel per input with every term's membership function."""
    plt = _pyplot()
    spec = controller.spec
    fig, axes = plt.subplots(len(spec.inputs), 1, figsize=(6.4, 2.4 * len(spec.inputs)),
                             squeeze=False)
    for ax, var in zip(axes[:, 0], spec.inputs, strict=True):
        xs = np.linspace(var.range[0], var.range[1], 601)
        for term in var.terms:
            ax.plot(xs, term.mf(xs), label=term.name.replace("_", " "))
        ax.set_xlim(*var.range)
        ax.set_ylim(-0.02, 1.05)
        ax.set_xlabel(var.description or var.name)
        ax.set_ylabel(f"μ({var.name})")
        ax.legend(loc="center right", fontsize="small")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{spec.name}: membership functions")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def surface_grid(controller: Controller, n: int = 61,
                 fixed: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray]:
    """(X, Y, Z) over the first two inputs; further inputs sit at ``fixed`` or mid-range."""
    spec = controller.spec
    a, b = spec.inputs[0], spec.inputs[1]
    X, Y = np.meshgrid(np.linspace(*a.range, n), np.linspace(*b.range, n))
    rest = []
    for var in spec.inputs[2:]:
        value = (fixed or {}).get(var.name, 0.5 * (var.range[0] + var.range[1]))
        rest.append(np.full_like(X, value))
    Z = controller.evaluate_batch(X, Y, *rest)
    return X, Y, Z


def plot_surface(controller: Controller, path: Path) -> Path:
    """The control surface over the first two inputs (a curve for one input)."""
    plt = _pyplot()
    spec = controller.spec
    if len(spec.inputs) == 1:
        var = spec.inputs[0]
        xs = np.linspace(*var.range, 601)
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        ax.plot(xs, controller.evaluate_batch(xs))
        ax.set_xlabel(var.name)
        ax.set_ylabel(spec.output.name)
        ax.grid(alpha=0.3)
    else:
        X, Y, Z = surface_grid(controller)
        fig = plt.figure(figsize=(6.4, 5.0))
        ax = fig.add_subplot(projection="3d")
        ax.plot_surface(X, Y, Z, cmap="coolwarm", linewidth=0, antialiased=True)
        ax.set_xlabel(spec.inputs[0].name)
        ax.set_ylabel(spec.inputs[1].name)
        ax.set_zlabel(spec.output.name)
        extra = ", ".join(f"{v.name} at mid-range" for v in spec.inputs[2:])
        if extra:
            ax.set_title(extra, fontsize="small")
    fig.suptitle(f"{spec.name}: control surface")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_controller(controller: Controller, out_dir: Path) -> list[Path]:
    """Both figures into ``out_dir`` as <name>_memberships.png and <name>_surface.png."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [plot_memberships(controller, out_dir / f"{controller.name}_memberships.png"),
            plot_surface(controller, out_dir / f"{controller.name}_surface.png")]
