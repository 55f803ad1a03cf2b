"""A 3D arm wearing a MyoPro-like elbow orthosis, built from viser primitives and driven by
telemetry frames (DESIGN.md "Telemetry frame").

The upper arm hangs from the shoulder; the forearm turns about the elbow by ``theta_deg``
(0 extended, 130 fully flexed). Upper arm, forearm and hand carry the orthosis: two cuffs, the
lateral struts and the motor housing at the elbow. The biceps and triceps are tinted by their
effort, the two pressure pads in the forearm cuff are coloured and thickened by their
pressure, a translucent forearm shows the intended angle (``theta_target_deg``, simulation
only) and a red ring with a label marks fighting. Session views call ``ArmModel.update`` with
each (decimated) frame; nothing here knows about sessions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

#: Segment lengths and radii in metres (an adult arm; the scene scales them up).
UPPER, FOREARM, HAND = 0.30, 0.26, 0.09
R_UPPER, R_FOREARM = 0.045, 0.037
SKIN = (226, 192, 170)
ACTIVE = (214, 48, 49)
SHELL = (58, 66, 78)
PAD_IDLE = (200, 205, 210)
PAD_FULL = (240, 120, 20)
GHOST = (80, 150, 230)


@dataclass(frozen=True)
class ArmLimits:
    """How frame values map to looks."""

    pressure_full_v: float = 3.0  # the pads' divider supply: full colour and thickness
    #: Fighting: the two pads differ by more than this fraction of full scale while the
    #: device moves, i.e. the shell presses hard on one side of the forearm.
    fighting_imbalance: float = 0.35


def _about_y(angle_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(angle_rad / 2), 0.0, math.sin(angle_rad / 2), 0.0)


def _mix(a: tuple[int, int, int], b: tuple[int, int, int], t: float) -> tuple[int, int, int]:
    t = min(1.0, max(0.0, t))
    return tuple(round(x + (y - x) * t) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


def _finite(frame: Mapping[str, Any], key: str) -> float | None:
    value = frame.get(key)
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def _ring(radius: float, n: int = 40) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    pts = np.column_stack([radius * np.cos(a), np.zeros_like(a), radius * np.sin(a)])
    return np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)


class ArmModel:
    """The arm under ``prefix`` in one client's (or the server's) scene."""

    def __init__(self, scene: viser.SceneApi, prefix: str = "/arm",
                 position: tuple[float, float, float] = (0.0, 0.0, 0.0), scale: float = 2.0,
                 limits: ArmLimits | None = None) -> None:
        self.limits = limits or ArmLimits()
        self.prefix = prefix
        s = scale
        self.root = scene.add_frame(prefix, show_axes=False, position=position)
        p = prefix
        # Upper arm, from the elbow (the root) up to the shoulder, and what it wears
        # (viser's cylinders stand along their local z axis).
        scene.add_cylinder(f"{p}/upper", R_UPPER * s, UPPER * s, SKIN,
                           position=(0, 0, UPPER * s / 2))
        self.biceps = scene.add_icosphere(f"{p}/biceps", 0.028 * s, SKIN,
                                          scale=(1.0, 1.0, 2.6),
                                          position=(0.034 * s, 0, 0.15 * s))
        self.triceps = scene.add_icosphere(f"{p}/triceps", 0.027 * s, SKIN,
                                           scale=(1.0, 1.0, 2.6),
                                           position=(-0.036 * s, 0, 0.16 * s))
        scene.add_cylinder(f"{p}/upper_cuff", (R_UPPER + 0.012) * s, 0.07 * s, SHELL,
                           opacity=0.85, position=(0, 0, 0.19 * s))
        scene.add_box(f"{p}/upper_strut", SHELL, dimensions=(0.02 * s, 0.012 * s, 0.2 * s),
                      position=(0, (R_UPPER + 0.016) * s, 0.11 * s))
        scene.add_box(f"{p}/motor", SHELL, dimensions=(0.075 * s, 0.045 * s, 0.075 * s),
                      position=(0, (R_UPPER + 0.03) * s, 0))
        # The forearm turns about the elbow's y axis; everything on it is a child of the joint.
        self.joint = scene.add_frame(f"{p}/elbow", show_axes=False)
        j = f"{p}/elbow"
        scene.add_icosphere(f"{j}/knuckle", R_UPPER * 0.95 * s, SKIN)
        scene.add_cylinder(f"{j}/forearm", R_FOREARM * s, FOREARM * s, SKIN,
                           position=(0, 0, -FOREARM * s / 2))
        scene.add_box(f"{j}/hand", SKIN, dimensions=(0.035 * s, 0.08 * s, HAND * s),
                      position=(0, 0, -(FOREARM + HAND / 2) * s))
        scene.add_cylinder(f"{j}/cuff", (R_FOREARM + 0.014) * s, 0.07 * s, SHELL,
                           opacity=0.6, position=(0, 0, -0.16 * s))
        scene.add_box(f"{j}/strut", SHELL, dimensions=(0.02 * s, 0.012 * s, 0.2 * s),
                      position=(0, (R_FOREARM + 0.018) * s, -0.1 * s))
        # The pads sit where the shell pushes the forearm: the flexion pad behind it (the
        # shell lifts the forearm from there), the extension pad in front.
        self._pad_at = (R_FOREARM + 0.006) * s
        self.pad_b = scene.add_box(f"{j}/pad_b", PAD_IDLE, dimensions=(1, 1, 1),
                                   scale=(0.01 * s, 0.04 * s, 0.05 * s),
                                   position=(-self._pad_at, 0, -0.16 * s))
        self.pad_t = scene.add_box(f"{j}/pad_t", PAD_IDLE, dimensions=(1, 1, 1),
                                   scale=(0.01 * s, 0.04 * s, 0.05 * s),
                                   position=(self._pad_at, 0, -0.16 * s))
        self._s = s
        # Where the person means to be (simulation only).
        self.intent = scene.add_frame(f"{p}/intent", show_axes=False, visible=False)
        scene.add_cylinder(f"{p}/intent/forearm", R_FOREARM * 1.02 * s, FOREARM * s, GHOST,
                           opacity=0.25, position=(0, 0, -FOREARM * s / 2))
        scene.add_box(f"{p}/intent/hand", GHOST, dimensions=(0.035 * s, 0.08 * s, HAND * s),
                      opacity=0.25, position=(0, 0, -(FOREARM + HAND / 2) * s))
        self.fight_ring = scene.add_line_segments(f"{p}/fighting", _ring(0.09 * s), ACTIVE,
                                                  thickness=0.008 * s, visible=False)
        self.fight_label = scene.add_label(f"{p}/fighting_label", "fighting",
                                           position=(0, 0, -0.14 * s), visible=False)
        self.fighting = False

    def update(self, frame: Mapping[str, Any]) -> None:
        """Pose and colour the arm from one telemetry frame (missing values leave their part
        as it was; a non-finite angle does not move the arm)."""
        theta = _finite(frame, "theta_deg")
        if theta is not None:
            self.joint.wxyz = _about_y(-math.radians(theta))
        target = _finite(frame, "theta_target_deg")
        self.intent.visible = target is not None
        if target is not None:
            self.intent.wxyz = _about_y(-math.radians(target))
        for muscle, key in ((self.biceps, "effort_b"), (self.triceps, "effort_t")):
            effort = _finite(frame, key)
            if effort is not None:
                muscle.color = _mix(SKIN, ACTIVE, effort / 100.0)
        full = self.limits.pressure_full_v
        levels = []
        for pad, key, side in ((self.pad_b, "pressure_b_v", -1), (self.pad_t, "pressure_t_v", 1)):
            volts = _finite(frame, key)
            if volts is None:
                levels.append(None)
                continue
            level = min(1.0, max(0.0, volts / full))
            levels.append(level)
            pad.color = _mix(PAD_IDLE, PAD_FULL, level)
            thick = (0.006 + 0.022 * level) * self._s
            pad.scale = (thick, 0.04 * self._s, 0.05 * self._s)
            pad.position = (side * (self._pad_at + thick / 2), 0.0, -0.16 * self._s)
        moving = frame.get("status") in ("flexing", "extending")
        b, t = levels
        self.fighting = bool(moving and b is not None and t is not None
                             and abs(b - t) > self.limits.fighting_imbalance)
        self.fight_ring.visible = self.fight_label.visible = self.fighting

    def remove(self) -> None:
        self.root.remove()
