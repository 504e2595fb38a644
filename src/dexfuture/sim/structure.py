"""One model structure per task: the randomised entities of a task padded to one MuJoCo layout.

Every episode of a task compiles its own model: sizes, placements and masses are drawn per seed, and two
tasks also draw a count — a mug's wall has 8–12 panels, a bowl's 12–16. A batched simulator (MuJoCo Warp)
steps copies of *one* model whose per-world fields (geom sizes and placements, body masses and inertias,
their bounding volumes) differ, so the element counts must agree. :func:`pad_plan` gives each entity the
largest count of every run of primitives its task draws; :func:`dexfuture.sim.scene.build_spec` inserts the
missing ones as **pad geoms**: of the run's kind, 0.1 mm across, massless, at the centre of the entity's
thickest primitive — inside solid material, where no finger or other entity reaches without pressing
several millimetres into the entity, and inside it for every analytic distance (so the fingertip distances
are unchanged). They are physics-neutral: a padded scene steps as its unpadded one to rounding
(tests/sim/test_structure.py); the pads are not part of the entity (its surface, anchors and BPS are the
entity's own).

A *run* is a maximal sequence of consecutive primitives of one kind and role (the mug: one bottom
cylinder, n wall boxes, three handle capsules). Episodes of one task must have the same sequence of runs;
only the lengths may differ.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dexfuture.sim.entities import EntitySpec, Primitive

PAD_SIZE_M = 1e-4  # half-extent / radius of a pad geom
PAD_SUFFIX = "_pad"  # geom-name suffix of a pad

# {slot: per primitive of that slot's entity, how many pad geoms follow it}
Pads = tuple[tuple[int, ...], ...]


def runs(entity: EntitySpec) -> list[tuple[str, str, int]]:
    """``[(kind, role, count), ...]`` of consecutive primitives of one kind and role, in order."""
    out: list[tuple[str, str, int]] = []
    for p in entity.primitives:
        if out and out[-1][:2] == (p.kind, p.role):
            out[-1] = (p.kind, p.role, out[-1][2] + 1)
        else:
            out.append((p.kind, p.role, 1))
    return out


def pad_plan(entity_sets: Sequence[Sequence[EntitySpec]], entity_slots: int) -> list[Pads]:
    """Per entity set (one episode's entities), the pads that bring it to the set-wide layout: per slot,
    per primitive, the number of pad geoms inserted after it (at the end of each short run). All sets
    must have the same number of entities (up to ``entity_slots``) and, per slot, the same sequence of
    runs (kind, role); a ValueError names the first slot that differs. A mesh run cannot be padded
    (a mesh's vertices are not a per-world field): differing mesh counts are an error."""
    sets = [list(s)[:entity_slots] for s in entity_sets]
    if not sets:
        return []
    counts = {len(s) for s in sets}
    if len(counts) != 1:
        raise ValueError(f"one structure needs the same number of entities in every episode, got {sorted(counts)}")
    plans: list[list[tuple[int, ...]]] = [[] for _ in sets]
    for slot in range(len(sets[0])):
        shapes = [[r[:2] for r in runs(s[slot])] for s in sets]
        for j, shape in enumerate(shapes):
            if shape != shapes[0]:
                raise ValueError(
                    f"entity slot {slot}: episodes differ in primitive layout ({sets[0][slot].name}: {shapes[0]}, "
                    f"{sets[j][slot].name}: {shape}); only run lengths may differ"
                )
        longest = np.max([[r[2] for r in runs(s[slot])] for s in sets], axis=0)
        for k, s in enumerate(sets):
            pads = []
            for (kind, _, n), most in zip(runs(s[slot]), longest):
                if most > n and kind == "mesh":
                    raise ValueError(f"entity slot {slot}: mesh runs of different lengths cannot share one structure")
                pads += [0] * (n - 1) + [int(most - n)]
            plans[k].append(tuple(pads))
    return [tuple(p) for p in plans]


def pad_primitive(entity: EntitySpec, kind: str) -> Primitive:
    """A pad geom of ``kind`` for ``entity``: :data:`PAD_SIZE_M` across, at the centre of the entity's
    thickest non-mesh primitive (largest inscribed half-thickness)."""
    solid = [p for p in entity.primitives if p.kind != "mesh"] or list(entity.primitives)
    centre = max(solid, key=_half_thickness).pos
    size = {"box": 3, "capsule": 2, "cylinder": 2, "sphere": 1, "ellipsoid": 3}[kind]
    return Primitive(kind, (PAD_SIZE_M,) * size, pos=tuple(centre), rgba=(0.0, 0.0, 0.0, 0.0), role="pad")


def _half_thickness(p: Primitive) -> float:
    s = p.size
    if p.kind in ("capsule", "sphere"):
        return s[0]
    if p.kind == "cylinder":
        return min(s[0], s[1])
    return min(s)
