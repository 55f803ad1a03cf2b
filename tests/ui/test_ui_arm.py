"""The 3D arm follows telemetry frames: elbow angle, intention, muscle tint, pads, fighting."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import viser

from clinic_ui.arm import ACTIVE, PAD_FULL, PAD_IDLE, SKIN, ArmModel


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _angle_about_y(wxyz: np.ndarray) -> float:
    w, x, y, z = wxyz
    assert abs(x) < 1e-9 and abs(z) < 1e-9
    return math.degrees(2 * math.atan2(y, w))


FRAME = {"t": 1.0, "theta_deg": 75.0, "theta_target_deg": 90.0, "effort_b": 100.0,
         "effort_t": 0.0, "pressure_b_v": 3.0, "pressure_t_v": 0.0, "status": "flexing"}


def test_elbow_and_intention_follow_the_frame(server):
    arm = ArmModel(server.scene, "/arm_a")
    arm.update(FRAME)
    assert _angle_about_y(arm.joint.wxyz) == pytest.approx(-75.0)
    assert arm.intent.visible and _angle_about_y(arm.intent.wxyz) == pytest.approx(-90.0)
    # A live device has no target; a NaN angle does not move the arm.
    arm.update({**FRAME, "theta_deg": float("nan"), "theta_target_deg": None})
    assert _angle_about_y(arm.joint.wxyz) == pytest.approx(-75.0)
    assert not arm.intent.visible
    arm.remove()


def test_muscles_pads_and_fighting(server):
    arm = ArmModel(server.scene, "/arm_b")
    arm.update(FRAME)
    assert tuple(arm.biceps.color) == ACTIVE and tuple(arm.triceps.color) == SKIN
    assert tuple(arm.pad_b.color) == PAD_FULL and tuple(arm.pad_t.color) == PAD_IDLE
    assert arm.pad_b.scale[0] > arm.pad_t.scale[0]
    assert arm.fighting and arm.fight_ring.visible
    arm.update({**FRAME, "pressure_b_v": 1.0, "pressure_t_v": 0.9})
    assert not arm.fighting and not arm.fight_label.visible
    arm.update({**FRAME, "status": "holding"})  # pressing while still is not fighting
    assert not arm.fighting
    arm.remove()
