"""Arm adapters: the manual (teach-pendant) arm and position parsing."""

from __future__ import annotations

import numpy as np
import pytest
from touchreg.hardware.arm import Arm, ManualArm, MotionArm, parse_position
from touchreg.hardware.errors import ErrorKind, HardwareError


@pytest.mark.parametrize("text", [
    "535.21 -0.03 779.78",
    "535.21, -0.03, 779.78",
    "(535.21; -0.03; 779.78)",
    "X 535.21 Y -0.03 Z 779.78",
    "x=535.21 y=-0.03 z=779.78",
    "X:535.21  Y:-0.03  Z:779.78  A:-89.97 B:0.03 C:0.00",
    "535.21 -0.03 779.78 -89.97 0.03 0.00",
    "QoKX;535.21;Y;-0.03;Z;779.78;A;-89.97;B;0.03;C;0.00;;7,0;50;0.00;00000000",  # MELFA PPOSF reply
])
def test_parse_position_formats(text: str) -> None:
    np.testing.assert_allclose(parse_position(text), [535.21, -0.03, 779.78])


@pytest.mark.parametrize("text", ["", "535.2 12", "hello", "1 2 3 4", "1 2 three"])
def test_parse_position_rejects_with_a_hint(text: str) -> None:
    with pytest.raises(HardwareError) as ei:
        parse_position(text)
    assert ei.value.kind is ErrorKind.ARM and "teach pendant" in str(ei.value)


def test_manual_arm() -> None:
    arm = ManualArm(require_fresh=True)
    assert isinstance(arm, Arm) and not isinstance(arm, MotionArm)
    with pytest.raises(HardwareError, match="no tip position entered"):
        arm.tip_position()
    arm.set_tip_position("10 20 30")
    np.testing.assert_allclose(arm.tip_position(), [10, 20, 30])
    with pytest.raises(HardwareError):  # a stale position is never re-used for the next touch
        arm.tip_position()
    arm.set_tip_position(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(arm.tip_position(), [1, 2, 3])
    with pytest.raises(HardwareError, match="not finite"):
        arm.set_tip_position(np.array([1.0, np.nan, 3.0]))
    relaxed = ManualArm()
    relaxed.set_tip_position("1 1 1")
    assert np.array_equal(relaxed.tip_position(), relaxed.tip_position())
