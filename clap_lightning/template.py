"""CLAP's fixed language-action template: an action chunk → "move forward 3 cm, ..., close gripper"."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# (positive phrase, negative phrase, unit) per dimension, in the action's order x, y, z, roll, pitch, yaw.
PHRASES = (
    ("move forward", "move back", "cm"),
    ("move left", "move right", "cm"),
    ("move up", "move down", "cm"),
    ("tilt left", "tilt right", "degrees"),
    ("tilt back", "tilt forward", "degrees"),
    ("rotate counterclockwise", "rotate clockwise", "degrees"),
)
"""(positive phrase, negative phrase, unit) of each dimension x, y, z, roll, pitch, yaw."""
PHRASE_ORDERS: dict[str, tuple[int, ...]] = {
    "xyz": (0, 1, 2, 3, 4, 5),
    "xzy": (0, 2, 1, 3, 4, 5),
}
"""Order of the phrases: ``xyz`` as the paper's appendix lists them, ``xzy`` as its Table 1 output and LAP's code."""
TEMPLATE_UNITS = ("physical", "raw")
"""``physical``: the dataset's declared units (true cm and degrees); ``raw``: the paper's formula on the raw action
values (100 × value cm, value rad in degrees: 20× larger centimetres on LIBERO's normalized actions)."""


@dataclass(frozen=True)
class ActionUnits:
    """The physical meaning of a dataset's action numbers, so the template speaks true centimetres.

    The defaults are LIBERO's: the OSC_POSE controller maps one action unit to 0.05 m and 0.5 rad, and
    the gripper command is -1 to open and +1 to close.

    Args:
        meters_per_unit: metres of end-effector translation per unit of the x/y/z action dimensions.
        radians_per_unit: radians of rotation per unit of the roll/pitch/yaw action dimensions.
        gripper_open: the gripper command value that means "open".
        gripper_close: the gripper command value that means "close".
    """

    meters_per_unit: float = 0.05
    radians_per_unit: float = 0.5
    gripper_open: float = -1.0
    gripper_close: float = 1.0

    def __post_init__(self) -> None:
        if self.gripper_open == self.gripper_close:
            raise ValueError("gripper_open and gripper_close must differ")

    def is_open(self, gripper: float) -> bool:
        """The gripper state a command means: the nearer of the two conventions' values (a tie is open)."""
        return abs(gripper - self.gripper_open) <= abs(gripper - self.gripper_close)


def round_half_away(x: float, step: float = 1.0) -> int:
    """Round to the nearest multiple of ``step``, halves away from zero (2.5 → 3, -2.5 → -3; not banker's)."""
    q = abs(x) / step
    return int(math.copysign(math.floor(q + 0.5 + 1e-9) * step, x))


def describe_phrase(dimension: int, sign: int) -> str:
    """The words of one dimension's phrase for a value of that sign (``move forward``, ``move back``)."""
    positive, negative, _ = PHRASES[dimension]
    return positive if sign > 0 else negative


def phrase(dimension: int, value: int) -> str:
    """One dimension's phrase for a non-zero rounded value (``move down 2 cm``)."""
    return f"{describe_phrase(dimension, value)} {abs(value)} {PHRASES[dimension][2]}"


def gripper_phrase(is_open: bool) -> str:
    """The description's last phrase."""
    return "open gripper" if is_open else "close gripper"


def largest_values(
    low: Sequence[float],
    high: Sequence[float],
    horizon: int,
    units: ActionUnits = ActionUnits(),
    template_units: str = "physical",
) -> tuple[int, ...]:
    """The largest number ``describe_chunk`` can write per dimension x … yaw, for chunks of ``horizon`` actions
    within ``low`` .. ``high`` (the data's per-dimension min / max): each sums to at most ``horizon`` times
    its largest magnitude."""
    check_template_options("xyz", template_units)
    if len(low) < 6 or len(high) < 6 or horizon < 1:
        raise ValueError(
            f"largest_values needs 6 dimensions and a positive horizon, got {len(low)}, {horizon}"
        )
    meters, radians = _scale(units, template_units)
    largest = [horizon * max(abs(float(a)), abs(float(b))) for a, b in zip(low[:6], high[:6], strict=True)]
    return tuple(
        [round_half_away(100.0 * meters * v) for v in largest[:3]]
        + [round_half_away(math.degrees(radians * v), 10) for v in largest[3:]]
    )


def _scale(units: ActionUnits, template_units: str) -> tuple[float, float]:
    """Metres and radians per action unit as the template speaks them (``raw``: the action values themselves)."""
    return (units.meters_per_unit, units.radians_per_unit) if template_units == "physical" else (1.0, 1.0)


def check_template_options(order: str, template_units: str) -> None:
    """Raise naming the option and its choices when a template option is unknown."""
    if order not in PHRASE_ORDERS:
        raise ValueError(f"template_order={order!r} is not one of {', '.join(PHRASE_ORDERS)}")
    if template_units not in TEMPLATE_UNITS:
        raise ValueError(f"template_units={template_units!r} is not one of {', '.join(TEMPLATE_UNITS)}")


def describe_chunk(
    chunk: np.ndarray,
    units: ActionUnits = ActionUnits(),
    order: str = "xyz",
    template_units: str = "physical",
) -> str:
    """The paper's template for one (h, 7) chunk of delta actions in dataset units.

    Sums each dimension over the chunk, converts to cm (rounded) and degrees (rounded to the nearest 10),
    phrases each non-zero component by its sign in ``order`` and appends the gripper phrase of the last step.
    ``template_units="raw"`` ignores the declared metres / radians per unit (the gripper convention still holds).
    """
    check_template_options(order, template_units)
    values, is_open = described_values(chunk, units, template_units)
    phrases = [phrase(i, values[i]) for i in PHRASE_ORDERS[order] if values[i] != 0]
    phrases.append(gripper_phrase(is_open))
    return ", ".join(phrases)


def described_values(
    chunk: np.ndarray, units: ActionUnits = ActionUnits(), template_units: str = "physical"
) -> tuple[list[int], bool]:
    """The numbers ``describe_chunk`` says for a (h, 7) chunk (x … yaw, signed; 0 for a dimension it leaves out)
    and whether its gripper phrase is "open"."""
    check_template_options("xyz", template_units)
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != 7:
        raise ValueError(f"the language-action template needs an (h, 7) chunk, got shape {chunk.shape}")
    total = chunk[:, :6].sum(axis=0)
    meters, radians = _scale(units, template_units)
    values = [round_half_away(100.0 * meters * v) for v in total[:3]]
    values += [round_half_away(math.degrees(radians * v), 10) for v in total[3:6]]
    return values, units.is_open(float(chunk[-1, 6]))


def described_means(
    said: dict[int, int],
    is_open: bool | None,
    horizon: int,
    units: ActionUnits = ActionUnits(),
    template_units: str = "physical",
) -> list[float | None]:
    """The per-step mean action a description states (x … yaw, gripper), ``describe_chunk`` read backwards.

    ``said`` holds each phrased dimension's signed number (``move back 3 cm``: ``{0: -3}``); a dimension the
    description leaves out summed to less than half its rounding step, so its mean is taken as 0. The gripper
    is its phrase's command (None before the phrase). Each translation mean is known to ±0.5 cm over the chunk,
    each rotation's to ±5 degrees: a prior for drafts, not the chunk's values.
    """
    check_template_options("xyz", template_units)
    meters, radians = _scale(units, template_units)
    means: list[float | None] = [said.get(d, 0) / (100.0 * meters) / horizon for d in range(3)]
    means += [math.radians(said.get(d, 0)) / radians / horizon for d in range(3, 6)]
    gripper = None if is_open is None else (units.gripper_open if is_open else units.gripper_close)
    return [*means, gripper]
