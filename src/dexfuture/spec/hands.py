"""Hand descriptions and the hand registry (the embodiment constants every layer may read).

A :class:`Hand` says everything the rest of the system needs to know about an embodiment without
reading its MuJoCo model: link (body) names in the canonical token order, hinge DoF names and limits,
fingertips, and the level-1 / level-2 link groups used by the tracking reward. A hand is registered
by name with a *builder* that adds its bodies, joints and actuators to an ``MjSpec`` body, so scenes
can hold any registered hand and new hands (e.g. Shadow) plug in without touching scene code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the builder works on MjSpec objects; describing a hand needs no MuJoCo
    import mujoco

SIDES = ("right", "left")
TIP_ORDER = ("thumb", "index", "middle", "ring", "pinky")
# The MANO topology every layout is sized for (DESIGN §2): per hand 28 links (link 0 = wrist/palm),
# 22 finger hinge DoF, 5 fingertips. A hand with another topology needs new layouts (and versions).
NUM_LINKS = 28
NUM_JOINTS = 22
NUM_TIPS = 5


@dataclass(frozen=True)
class Hand:
    """Static description of one hand of one side.

    ``link_names[0]`` is the wrist/palm body (the floating base); links ``1..n-1`` are the
    *non-wrist links* that appear in the target's Δ-link blocks (DESIGN §5: 27 × 3 for MANO).
    Names are unprefixed; :meth:`body` / :meth:`joint` add the scene prefix (``rh_`` / ``lh_``).
    """

    name: str
    side: str
    link_names: tuple[str, ...]
    dof_names: tuple[str, ...]
    tip_links: dict[str, int]  # finger name → link index, keys in TIP_ORDER
    level1_links: tuple[int, ...]
    level2_links: tuple[int, ...]
    dof_lower: np.ndarray = field(repr=False)  # (n_dof,) rad
    dof_upper: np.ndarray = field(repr=False)  # (n_dof,) rad
    builder: Callable[..., mujoco.MjsBody] = field(repr=False, compare=False)
    flexion_dofs: tuple[int, ...] = ()  # joints that close the hand (a grasp squeezes along them)

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise ValueError(f"hand side must be one of {SIDES}, got {self.side!r}")
        if set(self.tip_links) != set(TIP_ORDER):
            raise ValueError(f"hand {self.name}: tip_links must name {TIP_ORDER}")

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    @property
    def num_dofs(self) -> int:
        return len(self.dof_names)

    @property
    def prefix(self) -> str:
        return "rh_" if self.side == "right" else "lh_"

    @cached_property
    def tip_indices(self) -> tuple[int, ...]:
        """Link indices of the fingertips in TIP_ORDER (thumb, index, middle, ring, pinky)."""
        return tuple(self.tip_links[f] for f in TIP_ORDER)

    @cached_property
    def non_tip_links(self) -> tuple[int, ...]:
        """Non-wrist, non-tip links: the links E_j is averaged over."""
        tips = set(self.tip_indices)
        return tuple(i for i in range(1, self.num_links) if i not in tips)

    @cached_property
    def flexion_mask(self) -> np.ndarray:
        """``(n_dof,)`` 1.0 on the flexion joints, 0.0 elsewhere."""
        mask = np.zeros(self.num_dofs)
        mask[list(self.flexion_dofs)] = 1.0
        return mask

    def body(self, link: str | int) -> str:
        name = self.link_names[link] if isinstance(link, int) else link
        return self.prefix + name

    def joint(self, dof: str | int) -> str:
        name = self.dof_names[dof] if isinstance(dof, int) else dof
        return self.prefix + name

    def build(
        self,
        spec: mujoco.MjSpec,
        parent: mujoco.MjsBody | None = None,
        *,
        pos=(0.0, 0.0, 0.0),
        quat_xyzw=(0.0, 0.0, 0.0, 1.0),
    ) -> mujoco.MjsBody:
        """Add this hand (bodies, joints, actuators) to ``spec`` under ``parent`` (default: world)."""
        return self.builder(self, spec, parent or spec.worldbody, pos=pos, quat_xyzw=quat_xyzw)


_HANDS: dict[str, Callable[[str], Hand]] = {}


def register_hand(name: str):
    """Decorator: register ``factory(side) -> Hand`` under ``name``."""

    def wrap(factory: Callable[[str], Hand]):
        if name in _HANDS:
            raise ValueError(f"hand {name!r} registered twice")
        _HANDS[name] = factory
        return factory

    return wrap


def get_hand(name: str, side: str) -> Hand:
    if name not in _HANDS:
        raise KeyError(f"unknown hand {name!r}; registered: {sorted(_HANDS)}")
    return _HANDS[name](side)


def registered_hands() -> list[str]:
    return sorted(_HANDS)
