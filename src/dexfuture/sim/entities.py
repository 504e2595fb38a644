"""Scene entities (tools and objects): primitive geometry, surface vertices, anchors and BPS.

An entity is a rigid free body made of MuJoCo primitives (so collisions stay exact and cheap). Its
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
PRIMITIVE_KINDS = ("box", "capsule", "cylinder", "sphere", "ellipsoid")
BPS_RADIUS = 0.2  # m
BPS_DIM = 128
NUM_ANCHORS = 16
NUM_SURFACE_VERTICES = 2048


@dataclass(frozen=True)
class Primitive:
    """One MuJoCo primitive in the entity frame. ``size`` follows MuJoCo: box half-extents;
    capsule/cylinder (radius, half-length along local z); sphere (radius,); ellipsoid semi-axes.
    ``role`` tags parts the demo generators refer to (``handle``, ``blade``, ``bristles``, ...)."""

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)  # xyzw
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    role: str = ""

    def __post_init__(self) -> None:
        if self.kind not in PRIMITIVE_KINDS:
            raise ValueError(f"primitive kind must be one of {PRIMITIVE_KINDS}, got {self.kind!r}")
        need = {"box": 3, "capsule": 2, "cylinder": 2, "sphere": 1, "ellipsoid": 3}[self.kind]
        if len(self.size) != need or min(self.size) <= 0:
            raise ValueError(f"{self.kind} size needs {need} positive values, got {self.size}")

    def area(self) -> float:
        s = self.size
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
        if self.kind == "box":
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
        d["primitives"] = [asdict(p) for p in self.primitives]
        return d

    @classmethod
    def from_json(cls, d: dict) -> EntitySpec:
        prims = tuple(
            Primitive(**{k: tuple(v) if isinstance(v, list) else v for k, v in p.items()}) for p in d["primitives"]
        )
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
