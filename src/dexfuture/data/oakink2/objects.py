"""OakInk2 object meshes → entity specs: convex collision parts, mass from volume × a class density.

The mesh (``.obj`` / ``.ply``, metres, read with trimesh) is recentred on its bounding-box centre (the
entity origin; :class:`ObjectModel` keeps the offset so the recorded object poses can be moved with it).
A convex-enough mesh (closed: volume ≥ ``CONCAVE_RATIO`` of its hull's; open: area ≤ ``OPEN_AREA_RATIO``
of its hull's) collides as its convex hull; a concave one as the parts of an approximate convex
decomposition (CoACD). Hull vertices are thinned to at most
``MAX_PART_VERTICES`` by farthest-point sampling, which keeps the episode's entity JSON small. Mass =
density of the object's class (a keyword in its OakInk2 name) × the mesh volume (an open mesh: its hull's,
or its parts' where it is decomposed), clamped to what the hands can hold.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dexfuture.data.oakink2.layout import OakInk2Error
from dexfuture.sim.entities import EntitySpec, Primitive

log = logging.getLogger(__name__)

CONCAVE_RATIO = 0.85
OPEN_AREA_RATIO = 1.3
MAX_PART_VERTICES = 48
MAX_PARTS = 12
MAX_EXTENT_M = 1.5  # a mesh larger than this is not in metres (or not a hand-held object)
MASS_RANGE_KG = (0.02, 2.0)
DEFAULT_DENSITY = 600.0  # kg/m³
# kg/m³ by a keyword of the object's name (first match wins): solid volumes of scanned hand-held objects
CLASS_DENSITY = (
    ("knife", 2700.0), ("scissor", 2500.0), ("spoon", 2000.0), ("fork", 2000.0), ("spatula", 1200.0),
    ("mug", 1800.0), ("cup", 1200.0), ("bowl", 1500.0), ("plate", 1800.0), ("bottle", 400.0), ("kettle", 500.0),
    ("pot", 800.0), ("pan", 1200.0), ("brush", 500.0), ("board", 700.0), ("bread", 250.0), ("apple", 800.0),
    ("fruit", 900.0), ("banana", 900.0), ("sponge", 100.0), ("paper", 800.0), ("pen", 1100.0), ("box", 300.0),
)  # fmt: skip
OBJECT_RGBA = ((0.75, 0.55, 0.35, 1.0), (0.55, 0.65, 0.80, 1.0), (0.60, 0.75, 0.55, 1.0), (0.80, 0.70, 0.55, 1.0))


def class_density(name: str) -> float:
    """Density (kg/m³) of an object from a keyword of its name; :data:`DEFAULT_DENSITY` otherwise."""
    low = name.lower()
    return next((d for key, d in CLASS_DENSITY if key in low), DEFAULT_DENSITY)


@dataclass
class ObjectModel:
    """An OakInk2 object as an entity: the spec, and the mesh-frame offset of the entity origin."""

    obj_id: str
    spec: EntitySpec
    origin_in_mesh: np.ndarray  # (3,) m: entity origin in the mesh's own frame (the bounding-box centre)
    decomposed: bool
    volume_m3: float
    surface_vertices_mesh: np.ndarray  # (K, 3) mesh vertices, entity frame (for placing the scene on the table)

    def entity_pose(self, obj_to_world: np.ndarray) -> np.ndarray:
        """``(T, 4, 4)`` mesh → world transforms → entity → world transforms (origin moved to the centre)."""
        out = np.array(obj_to_world, dtype=np.float64, copy=True)
        out[:, :3, 3] += out[:, :3, :3] @ self.origin_in_mesh
        return out


def _thin(points: np.ndarray, k: int) -> np.ndarray:
    """At most ``k`` of ``points`` by farthest-point sampling (deterministic: starts at the lowest index)."""
    if len(points) <= k:
        return points
    chosen = [0]
    dist = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(points - points[i], axis=1))
    return points[chosen]


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices]


def _decompose(vertices: np.ndarray, faces: np.ndarray, path: Path) -> list[np.ndarray]:
    try:
        import coacd
    except ImportError:
        raise OakInk2Error(f"{path}: the object is concave and needs a convex decomposition, but coacd is not "
                           "installed (pip install coacd)") from None  # fmt: skip
    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64)), threshold=0.05,
        max_convex_hull=MAX_PARTS, max_ch_vertex=MAX_PART_VERTICES, resolution=1000, mcts_iterations=80,
        mcts_nodes=15, seed=0,
    )  # fmt: skip
    return [np.asarray(v, np.float64) for v, _ in parts if len(v) >= 4]


def load_object(path: Path, obj_id: str, *, name: str, entity_type: str, slot: int) -> ObjectModel:
    """Read one OakInk2 mesh and build its entity spec (see the module doc)."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:
        raise OakInk2Error(f"{path}: cannot read the mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) < 4 or len(mesh.faces) < 4:
        raise OakInk2Error(f"{path}: expected a triangle mesh with at least 4 vertices and faces")
    lo, hi = mesh.bounds
    if float(np.max(hi - lo)) > MAX_EXTENT_M:
        raise OakInk2Error(f"{path}: the mesh is {np.max(hi - lo):.2f} units across; expected metres "
                           f"(at most {MAX_EXTENT_M} m)")  # fmt: skip
    centre = (lo + hi) / 2
    vertices = np.asarray(mesh.vertices, np.float64) - centre
    hull_volume = float(mesh.convex_hull.volume)
    volume = float(abs(mesh.volume)) if mesh.is_watertight else 0.0
    if mesh.is_watertight:
        concave = volume < CONCAVE_RATIO * hull_volume
    else:  # an open mesh has no volume to compare: inner surfaces (a mug's inside) make its area exceed the hull's
        concave = float(mesh.area) > OPEN_AREA_RATIO * float(mesh.convex_hull.area)
        volume = hull_volume if not concave else 0.0
    if concave:
        parts = _decompose(vertices, np.asarray(mesh.faces), path)
        if not parts:
            raise OakInk2Error(f"{path}: the convex decomposition returned no part")
    else:
        parts = [vertices]
    rgba = OBJECT_RGBA[slot % len(OBJECT_RGBA)]
    prims = []
    for part in parts:
        hull = _thin(_hull_vertices(part), MAX_PART_VERTICES)
        try:
            prims.append(Primitive.convex(hull, rgba=rgba))
        except Exception as e:  # a flat sliver the hull cannot close
            log.debug("%s: dropped a degenerate convex part (%s)", path, e)
    if not prims:
        raise OakInk2Error(f"{path}: no convex part with volume (a flat mesh?)")
    if volume <= 0.0:
        volume = float(sum(p.volume() for p in prims))
    mass = float(np.clip(class_density(name) * volume, *MASS_RANGE_KG))
    spec = EntitySpec(
        name=f"{obj_id}".replace("@", "_"), type=entity_type, primitives=tuple(prims), mass=mass,
        meta={"source": "oakink2", "obj_id": obj_id, "obj_name": name, "mesh": path.name,
              "volume_m3": volume, "decomposed": bool(concave), "num_parts": len(prims)},
    )  # fmt: skip
    rng = np.random.default_rng(0)
    sample = vertices[rng.choice(len(vertices), size=min(2048, len(vertices)), replace=False)]
    return ObjectModel(obj_id=obj_id, spec=spec, origin_in_mesh=centre, decomposed=bool(concave),
                       volume_m3=volume, surface_vertices_mesh=sample)  # fmt: skip
