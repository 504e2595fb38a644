"""Hand–entity contacts of a simulated state: how deep the hands are inside the tools and how hard they grip.

A grasp in a soft-contact simulator can hold a tool by interpenetration (fingers several mm inside a
blade, pressing tens of N on a tool of a few tens of grams). :class:`ContactReader` reads, from an
``MjData`` whose contacts and constraint forces are current (after ``mj_forward`` or ``mj_step``), every
contact between a hand geom and an entity geom: its penetration depth and normal force
(``mujoco.mj_contactForce``), and per hand and entity the summed normal force and that force over the
entity's weight. Benchmarks and tests use it to keep the grasps physical.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexfuture.sim.scene import HAND_ENTITY_SLOT, Scene


@dataclass(frozen=True)
class HandContacts:
    """The K hand–entity contacts of one state, and their sums per hand and entity slot."""

    hand: np.ndarray  # (K,) int: 0 right, 1 left
    link: np.ndarray  # (K,) int: hand link index of the hand geom (0 = palm, LINK_NAMES order)
    slot: np.ndarray  # (K,) int: entity slot of the entity geom
    depth_m: np.ndarray  # (K,) m, penetration (−dist): > 0 inside, < 0 within the contact margin
    normal_force_n: np.ndarray  # (K,) N, normal force of the contact (≥ 0)
    grip_force_n: np.ndarray  # (2, n_entities) N, summed normal force of hand h on entity s
    weight_n: np.ndarray  # (n_entities,) N, m·g of each entity

    @property
    def grip_ratio(self) -> np.ndarray:
        """(2, n_entities) summed normal force of hand h on entity s ÷ the entity's weight."""
        return self.grip_force_n / self.weight_n[None]

    def own_grip(self) -> tuple[np.ndarray, np.ndarray]:
        """(force N (2,), ratio (2,)) of each hand on its own entity (right ↔ tool, left ↔ object);
        NaN for a hand whose entity slot does not exist."""
        force, ratio = np.full(2, np.nan), np.full(2, np.nan)
        for h, s in enumerate(HAND_ENTITY_SLOT):
            if s < len(self.weight_n):
                force[h], ratio[h] = self.grip_force_n[h, s], self.grip_ratio[h, s]
        return force, ratio

    def max_depth_m(self, hand: int | None = None) -> float:
        """Deepest penetration (m, 0 if no contact penetrates) of ``hand`` (or both) into any entity."""
        depth = self.depth_m if hand is None else self.depth_m[self.hand == hand]
        return float(max(depth.max(initial=0.0), 0.0))


class ContactReader:
    """Classifies a scene's geoms once (hand / link / entity slot); :meth:`read` then reads a state."""

    def __init__(self, scene: Scene):
        m = scene.model
        self.model = m
        self.geom_hand = np.full(m.ngeom, -1)
        self.geom_link = np.full(m.ngeom, -1)
        for h in range(2):
            for k, body in enumerate(scene.link_body_ids[h]):
                sel = m.geom_bodyid == body
                self.geom_hand[sel] = h
                self.geom_link[sel] = k
        self.geom_slot = np.full(m.ngeom, -1)
        for s in range(scene.num_entities):
            self.geom_slot[scene.entity_geoms(s)] = s
        gravity = float(np.linalg.norm(m.opt.gravity))
        self.weight_n = m.body_subtreemass[scene.entity_body_ids] * gravity
        self._force = np.zeros(6)

    def read(self, data: mujoco.MjData) -> HandContacts:
        """Hand–entity contacts of ``data`` (contacts and ``efc_force`` must be current)."""
        n = data.ncon
        g1, g2 = data.contact.geom1[:n], data.contact.geom2[:n]
        hand_first = (self.geom_hand[g1] >= 0) & (self.geom_slot[g2] >= 0)
        hand_second = (self.geom_hand[g2] >= 0) & (self.geom_slot[g1] >= 0)
        idx = np.flatnonzero(hand_first | hand_second)
        hand_geom = np.where(hand_first[idx], g1[idx], g2[idx])
        ent_geom = np.where(hand_first[idx], g2[idx], g1[idx])
        force = np.zeros(len(idx))
        for j, i in enumerate(idx):
            if data.contact.efc_address[i] >= 0:  # excluded contacts have no constraint rows
                mujoco.mj_contactForce(self.model, data, int(i), self._force)
                force[j] = abs(self._force[0])
        hand, slot = self.geom_hand[hand_geom], self.geom_slot[ent_geom]
        grip = np.zeros((2, len(self.weight_n)))
        np.add.at(grip, (hand, slot), force)
        return HandContacts(
            hand=hand, link=self.geom_link[hand_geom], slot=slot, depth_m=-data.contact.dist[idx].copy(),
            normal_force_n=force, grip_force_n=grip, weight_n=self.weight_n.copy(),
        )  # fmt: skip
