"""Scene entities (tools and objects): primitive geometry, surface vertices, anchors and BPS.

An entity is a rigid free body made of MuJoCo primitives (so collisions stay exact and cheap) or, for a
scanned object (OakInk2), of convex mesh parts (``kind="mesh"``: the parts of an approximate convex
decomposition, each a MuJoCo mesh geom, collisions exact on the convex part). A mesh part's ``size`` is
the half-extent of its vertices' bounding box in its own frame: the analytic distance queries (fingertip
distances, task conditions) use that box as the part's stand-in (:attr:`Primitive.analytic_kind`). Its
*surface vertices* are a deterministic sample of the primitives' surfaces in the entity frame; they
play the role of mesh vertices: anchors are evenly spaced vertex indices (paper §A, tokenisation), and
the BPS descriptor is the distance from each of 128 fixed basis points (a ball of radius 0.2 m,
DESIGN §3) to the nearest surface vertex.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from dexfuture.geometry.rotations import quat_rotate

ENTITY_TYPES = ("tool", "object")
PRIMITIVE_KINDS = ("box", "capsule", "cylinder", "sphere", "ellipsoid", "mesh")
BPS_RADIUS = 0.2  # m
BPS_DIM = 128
NUM_ANCHORS = 16
NUM_SURFACE_VERTICES = 2048


@dataclass(frozen=True)
class Primitive:
    """One MuJoCo primitive in the entity frame. ``size`` follows MuJoCo: box half-extents;
    capsule/cylinder (radius, half-length along local z); sphere (radius,); ellipsoid semi-axes.
    ``role`` tags parts the demo generators refer to (``handle``, ``blade``, ``bristles``, ...).
    ``kind="mesh"`` is a convex part: ``vertices`` (m, the part's own frame, ≥ 4 not coplanar) and ``size``
    the half-extents of their bounding box, which is centred on the part's origin (:meth:`convex`)."""

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)  # xyzw
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    role: str = ""
    vertices: tuple[tuple[float, float, float], ...] = ()  # mesh parts only

    def __post_init__(self) -> None:
        if self.kind not in PRIMITIVE_KINDS:
            raise ValueError(f"primitive kind must be one of {PRIMITIVE_KINDS}, got {self.kind!r}")
        need = {"box": 3, "capsule": 2, "cylinder": 2, "sphere": 1, "ellipsoid": 3, "mesh": 3}[self.kind]
        if len(self.size) != need or min(self.size) <= 0:
            raise ValueError(f"{self.kind} size needs {need} positive values, got {self.size}")
        if self.kind == "mesh":
            verts = np.asarray(self.vertices, dtype=float)
            if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 4:
                raise ValueError(f"mesh part needs (n >= 4, 3) vertices, got shape {verts.shape}")
            object.__setattr__(self, "vertices", tuple(tuple(float(c) for c in v) for v in verts))
        elif self.vertices:
            raise ValueError(f"{self.kind} primitive takes no vertices (only kind='mesh' does)")

    @classmethod
    def convex(cls, vertices_entity: np.ndarray, *, rgba=(0.6, 0.6, 0.6, 1.0), role: str = "",
               decimals: int = 5) -> Primitive:
        """A convex mesh part from its vertices in the entity frame ``(n, 3)`` m: the part's origin is the
        centre of their bounding box (axes = the entity's), vertices rounded to ``decimals`` (10 µm)."""
        v = np.asarray(vertices_entity, dtype=float)
        lo, hi = v.min(axis=0), v.max(axis=0)
        centre = (lo + hi) / 2
        half = np.maximum((hi - lo) / 2, 1e-4)
        local = np.round(v - centre, decimals)
        return cls("mesh", tuple(float(h) for h in half), pos=tuple(float(c) for c in centre),
                   rgba=tuple(rgba), role=role, vertices=tuple(map(tuple, local)))  # fmt: skip

    @property
    def analytic_kind(self) -> str:
        """The kind whose analytic signed distance stands for this primitive (a mesh part: its bounding box)."""
        return "box" if self.kind == "mesh" else self.kind

    def hull(self):
        """``scipy.spatial.ConvexHull`` of a mesh part's vertices (part frame)."""
        from scipy.spatial import ConvexHull

        return ConvexHull(np.asarray(self.vertices))

    def volume(self) -> float:
        """Volume (m³) of the primitive (a mesh part: of its convex hull)."""
        s = self.size
        if self.kind == "mesh":
            return float(self.hull().volume)
        if self.kind == "box":
            return 8 * s[0] * s[1] * s[2]
        if self.kind == "sphere":
            return 4 / 3 * np.pi * s[0] ** 3
        if self.kind == "ellipsoid":
            return 4 / 3 * np.pi * s[0] * s[1] * s[2]
        if self.kind == "cylinder":
            return np.pi * s[0] ** 2 * 2 * s[1]
        return np.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * np.pi * s[0] ** 3

    def area(self) -> float:
        s = self.size
        if self.kind == "mesh":
            return float(self.hull().area)
        if self.kind == "box":
            return 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
        if self.kind == "capsule":
            return 4 * np.pi * s[0] ** 2 + 2 * np.pi * s[0] * 2 * s[1]
        if self.kind == "cylinder":
            return 2 * np.pi * s[0] ** 2 + 2 * np.pi * s[0] * 2 * s[1]
        if self.kind == "sphere":
            return 4 * np.pi * s[0] ** 2
        a, b, c = s  # Knud Thomsen's approximation
        p = 1.6075
        return 4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points on the surface, in the entity frame → (n, 3)."""
        s = self.size
        if self.kind == "mesh":
            pts = _sample_hull_surface(self.hull(), n, rng)
        elif self.kind == "box":
            face_area = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]] * 2)
            face = rng.choice(6, size=n, p=face_area / face_area.sum())
            pts = rng.uniform(-1, 1, size=(n, 3)) * np.asarray(s)
            axis = face % 3
            sign = np.where(face < 3, 1.0, -1.0)
            pts[np.arange(n), axis] = sign * np.asarray(s)[axis]
        elif self.kind in ("sphere", "ellipsoid"):
            d = rng.normal(size=(n, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            pts = d * (np.asarray(s * 3 if self.kind == "sphere" else s))
        else:
            r, h = s
            side_area = 2 * np.pi * r * 2 * h
            cap_area = (4 * np.pi * r**2) if self.kind == "capsule" else 2 * np.pi * r**2
            on_side = rng.uniform(size=n) < side_area / (side_area + cap_area)
            phi = rng.uniform(0, 2 * np.pi, size=n)
            pts = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-h, h, size=n)], axis=1)
            caps = ~on_side
            if self.kind == "capsule":
                d = rng.normal(size=(caps.sum(), 3))
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                d[:, 2] = np.abs(d[:, 2]) * np.where(rng.uniform(size=len(d)) < 0.5, 1, -1)
                pts[caps] = d * r + np.stack([0 * d[:, 2], 0 * d[:, 2], np.sign(d[:, 2]) * h], 1)
            else:
                rad = r * np.sqrt(rng.uniform(size=caps.sum()))
                pts[caps, 0] = rad * np.cos(phi[caps])
                pts[caps, 1] = rad * np.sin(phi[caps])
                pts[caps, 2] = np.where(rng.uniform(size=caps.sum()) < 0.5, h, -h)
        return quat_rotate(np.asarray(self.quat), pts) + np.asarray(self.pos)


def _sample_hull_surface(hull, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform on the triangles of a convex hull → (n, 3)."""
    tri = hull.points[hull.simplices]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    a, b = rng.uniform(size=(2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[face]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


@dataclass(frozen=True)
class EntitySpec:
    """A tool or object: name, type, primitives, mass (kg) and sliding friction."""

    name: str
    type: str
    primitives: tuple[Primitive, ...]
    mass: float
    friction: float = 1.0
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.type not in ENTITY_TYPES:
            raise ValueError(f"entity {self.name}: type must be one of {ENTITY_TYPES}, got {self.type!r}")
        if not self.primitives:
            raise ValueError(f"entity {self.name}: needs at least one primitive")
        if self.mass <= 0:
            raise ValueError(f"entity {self.name}: mass must be > 0 kg, got {self.mass}")

    @property
    def type_index(self) -> int:
        return ENTITY_TYPES.index(self.type)

    def parts(self, role: str) -> list[Primitive]:
        return [p for p in self.primitives if p.role == role]

    def surface_vertices(self, n: int = NUM_SURFACE_VERTICES) -> np.ndarray:
        """Deterministic surface sample in the entity frame → (n, 3), grouped by primitive."""
        areas = np.array([p.area() for p in self.primitives])
        counts = np.floor(areas / areas.sum() * n).astype(int)
        counts[np.argmax(areas)] += n - counts.sum()
        rng = np.random.default_rng(0)
        return np.concatenate([p.sample_surface(c, rng) for p, c in zip(self.primitives, counts)], axis=0)

    def anchors(self, num: int = NUM_ANCHORS) -> np.ndarray:
        """Anchor points (entity frame) at evenly spaced vertex indices → (num, 3)."""
        verts = self.surface_vertices()
        idx = np.linspace(0, len(verts) - 1, num).round().astype(int)
        return verts[idx]

    def bps(self) -> np.ndarray:
        """Basis-point-set descriptor (m) → (128,): distance from each basis point to the surface."""
        tree = cKDTree(self.surface_vertices(4 * NUM_SURFACE_VERTICES))
        dist, _ = tree.query(bps_basis())
        return dist.astype(np.float32)

    def to_json(self) -> dict:
        d = asdict(self)
        d["primitives"] = [_primitive_json(p) for p in self.primitives]
        return d

    @classmethod
    def from_json(cls, d: dict) -> EntitySpec:
        def value(key, v):
            if key == "vertices":
                return tuple(tuple(c) for c in v)
            return tuple(v) if isinstance(v, list) else v

        prims = tuple(Primitive(**{k: value(k, v) for k, v in p.items()}) for p in d["primitives"])
        return cls(
            name=d["name"],
            type=d["type"],
            primitives=prims,
            mass=float(d["mass"]),
            friction=float(d.get("friction", 1.0)),
            meta=dict(d.get("meta", {})),
        )

    def dumps(self) -> str:
        return json.dumps(self.to_json())


def _primitive_json(p: Primitive) -> dict:
    d = asdict(p)
    if not p.vertices:  # primitives of the analytic kinds keep their pre-mesh JSON
        del d["vertices"]
    return d


_BPS_BASIS: np.ndarray | None = None


def bps_basis() -> np.ndarray:
    """The fixed BPS basis: 128 points uniform in a ball of radius 0.2 m (seeded) → (128, 3)."""
    global _BPS_BASIS
    if _BPS_BASIS is None:
        rng = np.random.default_rng(20260)
        d = rng.normal(size=(BPS_DIM, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = BPS_RADIUS * rng.uniform(size=(BPS_DIM, 1)) ** (1 / 3)
        _BPS_BASIS = d * r
        _BPS_BASIS.setflags(write=False)
    return _BPS_BASIS
