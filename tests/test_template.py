"""The CLAP language-action template, with hand-computed chunks (LIBERO units: 0.05 m, 0.5 rad per unit)."""

import math

import numpy as np
import pytest

from clap_lightning.template import (
    ActionUnits,
    describe_chunk,
    described_means,
    largest_values,
    round_half_away,
)


def chunk(**per_step):
    """An 8-step chunk with the given per-step values in action units."""
    names = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    out = np.zeros((8, 7))
    for name, value in per_step.items():
        out[:, names.index(name)] = value
    return out


def test_paper_example_forward_down_close():
    # 8 × 0.075 units × 0.05 m = 3 cm forward; 8 × -0.05 × 0.05 m = -2 cm (down); gripper +1 = close.
    assert (
        describe_chunk(chunk(x=0.075, z=-0.05, gripper=1.0))
        == "move forward 3 cm, move down 2 cm, close gripper"
    )


def test_all_zero_motion_is_only_the_gripper_phrase():
    assert describe_chunk(chunk(gripper=-1.0)) == "open gripper"
    assert describe_chunk(chunk(gripper=1.0)) == "close gripper"


def test_every_axis_and_sign_in_order():
    c = chunk(x=-0.1, y=0.05, z=0.125, roll=0.025, pitch=-0.05, yaw=0.0875, gripper=-1.0)
    # x: -0.8 u → -4 cm; y: 0.4 u → 2 cm; z: 1.0 u → 5 cm;
    # roll: 0.2 u → 0.1 rad = 5.73° → 10; pitch: -0.4 u → -0.2 rad = -11.46° → -10; yaw: 0.7 u → 0.35 rad = 20.05° → 20.
    assert describe_chunk(c) == (
        "move back 4 cm, move left 2 cm, move up 5 cm, tilt left 10 degrees, tilt forward 10 degrees, "
        "rotate counterclockwise 20 degrees, open gripper"
    )
    c = chunk(y=-0.05, roll=-0.05, pitch=0.05, yaw=-0.0875, gripper=1.0)
    assert describe_chunk(c) == (
        "move right 2 cm, tilt right 10 degrees, tilt back 10 degrees, rotate clockwise 20 degrees, close gripper"
    )


def test_small_motion_rounds_to_nothing_and_halves_round_away_from_zero():
    # 0.4 cm forward rounds to 0 and is dropped; 4° of roll rounds to 0.
    assert describe_chunk(chunk(x=0.01, roll=0.00872, gripper=1.0)) == "close gripper"
    # 2.5 cm → 3 cm, -2.5 cm → -3 cm (not banker's rounding); 15° → 20°.
    assert describe_chunk(chunk(y=0.0625, gripper=-1.0)) == "move left 3 cm, open gripper"
    assert describe_chunk(chunk(y=-0.0625, gripper=-1.0)) == "move right 3 cm, open gripper"
    assert (
        round_half_away(15.0, 10) == 20
        and round_half_away(-15.0, 10) == -20
        and round_half_away(14.9, 10) == 10
    )


def test_gripper_comes_from_the_last_step_and_the_declared_convention():
    c = chunk(gripper=-1.0)
    c[-1, 6] = 1.0
    assert describe_chunk(c) == "close gripper"
    # A dataset with the paper's {0 = close, 1 = open} convention and metre/radian actions.
    units = ActionUnits(meters_per_unit=1.0, radians_per_unit=1.0, gripper_open=1.0, gripper_close=0.0)
    assert describe_chunk(chunk(z=0.01, gripper=1.0), units) == "move up 8 cm, open gripper"
    assert describe_chunk(chunk(gripper=0.2), units) == "close gripper"


def test_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"\(h, 7\)"):
        describe_chunk(np.zeros((8, 6)))


def test_phrase_order_option_writes_x_z_y_like_the_papers_table():
    c = chunk(x=0.075, y=0.05, z=-0.05, gripper=1.0)
    assert describe_chunk(c) == "move forward 3 cm, move left 2 cm, move down 2 cm, close gripper"
    assert (
        describe_chunk(c, order="xzy") == "move forward 3 cm, move down 2 cm, move left 2 cm, close gripper"
    )
    with pytest.raises(ValueError, match="template_order='zyx' is not one of xyz, xzy"):
        describe_chunk(c, order="zyx")


def test_raw_units_option_applies_the_formula_to_the_action_values():
    # 8 × 0.075 = 0.6 action units: 3 cm in LIBERO's declared units, 60 "cm" raw (20× larger);
    # yaw 8 × 0.0875 = 0.7 units: 0.35 rad = 20° declared, 0.7 rad = 40° raw.
    c = chunk(x=0.075, yaw=0.0875, gripper=-1.0)
    assert describe_chunk(c) == "move forward 3 cm, rotate counterclockwise 20 degrees, open gripper"
    assert describe_chunk(c, template_units="raw") == (
        "move forward 60 cm, rotate counterclockwise 40 degrees, open gripper"
    )
    with pytest.raises(ValueError, match="template_units='metric' is not one of physical, raw"):
        describe_chunk(c, template_units="metric")


def test_largest_values_are_what_a_chunk_within_the_range_can_sum_to():
    low, high = [-0.9375] * 3 + [-0.375] * 3 + [-1.0], [0.9375] * 3 + [0.2] * 3 + [1.0]
    # 8 × 0.9375 units × 5 cm = 37.5 → 38 cm; 8 × 0.375 × 0.5 rad = 1.5 rad = 85.9° → 90 degrees
    assert largest_values(low, high, 8) == (38, 38, 38, 90, 90, 90)
    # raw: 100 × 8 × 0.9375 = 750 "cm"; 8 × 0.375 rad = 171.9° → 170
    assert largest_values(low, high, 8, template_units="raw") == (750, 750, 750, 170, 170, 170)
    # the largest chunk the template can describe says exactly that
    chunk = np.tile(high, (8, 1))
    chunk[:, 3:6] = -0.375
    assert describe_chunk(chunk) == (
        "move forward 38 cm, move left 38 cm, move up 38 cm, tilt right 90 degrees, tilt forward 90 degrees, "
        "rotate clockwise 90 degrees, close gripper"
    )


def test_described_means_read_the_template_backwards():
    # "move forward 4 cm, move down 2 cm, rotate counterclockwise 10 degrees, close gripper" over 8 steps
    means = described_means({0: 4, 2: -2, 5: 10}, False, 8)
    yaw = math.radians(10) / 0.5 / 8  # 10 degrees = 0.349 units over the chunk
    assert means == pytest.approx([0.1, 0.0, -0.05, 0.0, 0.0, yaw, 1.0])  # 4 cm = 0.8 units; close = +1
    # a chunk holding those means is described by the same numbers
    assert describe_chunk(chunk(x=0.1, z=-0.05, yaw=yaw, gripper=1.0)) == (
        "move forward 4 cm, move down 2 cm, rotate counterclockwise 10 degrees, close gripper"
    )
    assert described_means({}, None, 8)[6] is None  # before the gripper phrase
    raw = described_means({0: 4}, True, 8, template_units="raw")  # the paper's 100 × value cm
    assert raw[0] == pytest.approx(0.005) and raw[6] == -1.0
