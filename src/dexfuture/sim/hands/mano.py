"""MANO-topology robot hand generated with MjSpec (DESIGN §2), right and left (mirror).

Topology per hand: 28 links = palm + 4 fingers × (MCP abduction ``1y``, MCP flexion ``1z``, PIP ``2``,
DIP ``3``) + thumb (CMC ``1x,1y,1z``, MCP ``2y,2z``, IP ``3``) + 5 fixed fingertips; 22 hinge DoF.
The link order follows the ArtiMano convention used by the paper's predecessors, so that link index
``k`` means the same body here and in their target layout (tips at 5, 10, 15, 20, 27).

Hand-local frame (right hand): ``x`` points from the wrist to the fingers, ``y`` out of the palm
(volar), ``z = x × y`` towards the thumb. Finger flexion is a positive rotation about the bone's local
``z`` (curls towards the palm), abduction is about local ``y``. The left hand mirrors the right across
its local ``z = 0`` plane: positions ``p ↦ Mp``, frames ``R ↦ MRM``, hinge axes ``a ↦ −Ma`` with
``M = diag(1, 1, −1)``, so equal joint angles give mirror-image poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexfuture.geometry.rotations import mat_to_quat, xyzw_to_wxyz
from dexfuture.spec.hands import Hand, register_hand

FINGERS = ("index", "middle", "pinky", "ring")  # ArtiMano link order: index, middle, pinky, ring, thumb

LINK_NAMES: tuple[str, ...] = (
    "palm",
    *(f"{f}{s}" for f in ("index",) for s in ("1y", "1z", "2", "3", "_tip")),
    *(f"{f}{s}" for f in ("middle",) for s in ("1y", "1z", "2", "3", "_tip")),
    *(f"{f}{s}" for f in ("pinky",) for s in ("1y", "1z", "2", "3", "_tip")),
    *(f"{f}{s}" for f in ("ring",) for s in ("1y", "1z", "2", "3", "_tip")),
    "thumb1x", "thumb1y", "thumb1z", "thumb2y", "thumb2z", "thumb3", "thumb_tip",
)  # fmt: skip
DOF_NAMES: tuple[str, ...] = tuple(
    f"j_{b}" for b in LINK_NAMES if b != "palm" and not b.endswith("_tip")
)  # 22 hinges, each named after the body it moves
TIP_LINKS = {"thumb": 27, "index": 5, "middle": 10, "ring": 20, "pinky": 15}
LEVEL1_LINKS = (1, 2, 6, 7, 11, 12, 16, 17, 21, 22, 23)  # MCP bodies and thumb CMC
LEVEL2_LINKS = (3, 4, 8, 9, 13, 14, 18, 19, 24, 25, 26)  # PIP/DIP bodies and thumb MCP/IP

HAND_CONTYPE = 2  # hands collide with entities and the table, never with themselves or each other
HAND_CONAFFINITY = 1
SKIN_RGBA = {"right": (0.86, 0.68, 0.56, 1.0), "left": (0.78, 0.62, 0.52, 1.0)}


@dataclass(frozen=True)
class FingerGeometry:
    mcp_pos: tuple[float, float, float]  # MCP joint in the palm frame (m)
    lengths: tuple[float, float, float]  # proximal, middle, distal phalanx (m)
    radii: tuple[float, float, float]  # capsule radii (m)
    splay: float  # rest rotation about the volar axis (rad), + spreads away from the thumb
    abduction: float  # abduction limit (rad)


# Adult-hand proportions (palm ≈ 9 cm long, 8 cm wide; middle finger ≈ 10 cm).
FINGER_GEOMETRY = {
    "index": FingerGeometry((0.088, 0.0, 0.026), (0.044, 0.026, 0.021), (0.0095, 0.0086, 0.0078), -0.06, 0.40),
    "middle": FingerGeometry((0.092, 0.0, 0.006), (0.048, 0.029, 0.023), (0.0097, 0.0088, 0.0080), 0.0, 0.35),
    "ring": FingerGeometry((0.087, 0.0, -0.013), (0.045, 0.028, 0.022), (0.0093, 0.0084, 0.0076), 0.06, 0.35),
    "pinky": FingerGeometry((0.078, 0.002, -0.031), (0.035, 0.021, 0.019), (0.0082, 0.0075, 0.0070), 0.14, 0.40),
}
THUMB_CMC = (0.022, 0.014, 0.024)
THUMB_DIR = (0.55, 0.35, 0.75)  # rest direction of the thumb metacarpal (palm frame)
THUMB_CURL = (0.30, 0.75, -0.60)  # direction the thumb flexes towards (across the palm)
THUMB_LENGTHS = (0.046, 0.032, 0.026)
THUMB_RADII = (0.0120, 0.0105, 0.0095)
PALM_RADIUS = 0.0115

# Joint limits (rad) and position-actuator stiffness (N·m/rad) per DoF kind. The stiffness sets how far
# past contact a grasp's targets must be for a given grip: at these values a fingertip pressing with 1 N
# is about 1.3 mm past the surface (a quarter of the stiffness put it 5 mm inside, and the reference's
# fingertips so deep in the tool that they no longer look like touching it).
FINGER_LIMITS = {"1z": (-0.35, 1.60), "2": (-0.05, 1.80), "3": (-0.05, 1.40)}
THUMB_LIMITS = {"1x": (-0.70, 0.70), "1y": (-0.60, 0.60), "1z": (-0.50, 1.00), "2y": (-0.40, 0.40),
                "2z": (-0.30, 1.10), "3": (-0.30, 1.30)}  # fmt: skip
KP = {"1y": 4.0, "1z": 8.0, "2": 4.8, "3": 2.4, "t1x": 4.0, "t1y": 6.0, "t1z": 8.0, "t2y": 4.0, "t2z": 4.8, "t3": 2.4}
MAX_FINGER_TORQUE = 1.5  # N·m
JOINT_DAMPING = 0.02
JOINT_ARMATURE = 5e-4

_MIRROR = np.diag([1.0, 1.0, -1.0])


class _Frame:
    """Maps right-hand geometry to the requested side (identity for right, mirror for left)."""

    def __init__(self, side: str):
        self.m = np.eye(3) if side == "right" else _MIRROR

    def pos(self, p) -> list[float]:
        return (self.m @ np.asarray(p, dtype=float)).tolist()

    def axis(self, a) -> list[float]:
        a = np.asarray(a, dtype=float)
        return a.tolist() if self.m is not _MIRROR else (-(self.m @ a)).tolist()

    def quat_wxyz(self, rot: np.ndarray) -> list[float]:
        r = self.m @ rot @ self.m
        return xyzw_to_wxyz(mat_to_quat(r)).tolist()


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _thumb_frame() -> np.ndarray:
    x = np.asarray(THUMB_DIR, float)
    x /= np.linalg.norm(x)
    y = np.asarray(THUMB_CURL, float)
    y = y - y.dot(x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _capsule(body: mujoco.MjsBody, frame: _Frame, start, end, radius: float, rgba) -> None:
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[*frame.pos(start), *frame.pos(end)],
        size=[radius, 0, 0],
        rgba=rgba,
        contype=HAND_CONTYPE,
        conaffinity=HAND_CONAFFINITY,
        condim=4,
        friction=[1.2, 0.02, 0.001],
        priority=1,
        solref=[0.01, 1.0],
    )


def _massless_link(body: mujoco.MjsBody) -> None:
    """Bodies with a joint but no geometry (MCP abduction, thumb CMC) carry a tiny explicit inertia."""
    body.explicitinertial = True
    body.mass = 2e-3
    body.inertia = [2e-8, 2e-8, 2e-8]


def _hinge(spec: mujoco.MjSpec, body: mujoco.MjsBody, frame: _Frame, name: str, axis, limits, kp: float):
    body.add_joint(
        name=name,
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=frame.axis(axis),
        range=list(limits),
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=JOINT_DAMPING,
        armature=JOINT_ARMATURE,
    )
    act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_position(kp=kp, dampratio=1.0)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = list(limits)
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-MAX_FINGER_TORQUE, MAX_FINGER_TORQUE]


def _build_mano(hand: Hand, spec: mujoco.MjSpec, parent: mujoco.MjsBody, *, pos, quat_xyzw) -> mujoco.MjsBody:
    frame = _Frame(hand.side)
    rgba = SKIN_RGBA[hand.side]
    p = hand.prefix
    wrist = parent.add_body(name=p + "palm", pos=list(pos), quat=xyzw_to_wxyz(np.asarray(quat_xyzw)).tolist())
    wrist.gravcomp = 1.0
    wrist.add_freejoint(name=p + "wrist")
    wrist.add_site(name=p + "palm_center", pos=frame.pos((0.055, 0.012, 0.0)), size=[0.004, 0, 0])

    # Palm: one capsule per metacarpal ray, narrowing towards the wrist, plus the thenar pad.
    for finger in FINGERS:
        g = FINGER_GEOMETRY[finger]
        mcp = np.asarray(g.mcp_pos)
        _capsule(wrist, frame, (0.016, 0.0, 0.6 * mcp[2]), (mcp[0] - 0.012, mcp[1], mcp[2]), PALM_RADIUS, rgba)
    _capsule(wrist, frame, (0.012, 0.004, 0.008), np.asarray(THUMB_CMC) * 0.9, PALM_RADIUS, rgba)

    for finger in FINGERS:
        g = FINGER_GEOMETRY[finger]
        b1y = wrist.add_body(name=p + f"{finger}1y", pos=frame.pos(g.mcp_pos), quat=frame.quat_wxyz(_rot_y(g.splay)))
        _massless_link(b1y)
        _hinge(spec, b1y, frame, p + f"j_{finger}1y", (0, 1, 0), (-g.abduction, g.abduction), KP["1y"])
        b1z = b1y.add_body(name=p + f"{finger}1z")
        _hinge(spec, b1z, frame, p + f"j_{finger}1z", (0, 0, 1), FINGER_LIMITS["1z"], KP["1z"])
        _capsule(b1z, frame, (0, 0, 0), (g.lengths[0], 0, 0), g.radii[0], rgba)
        b2 = b1z.add_body(name=p + f"{finger}2", pos=frame.pos((g.lengths[0], 0, 0)))
        _hinge(spec, b2, frame, p + f"j_{finger}2", (0, 0, 1), FINGER_LIMITS["2"], KP["2"])
        _capsule(b2, frame, (0, 0, 0), (g.lengths[1], 0, 0), g.radii[1], rgba)
        b3 = b2.add_body(name=p + f"{finger}3", pos=frame.pos((g.lengths[1], 0, 0)))
        _hinge(spec, b3, frame, p + f"j_{finger}3", (0, 0, 1), FINGER_LIMITS["3"], KP["3"])
        _capsule(b3, frame, (0, 0, 0), (g.lengths[2] - g.radii[2], 0, 0), g.radii[2], rgba)
        tip = b3.add_body(name=p + f"{finger}_tip", pos=frame.pos((g.lengths[2], 0, 0)))
        tip.add_site(name=p + f"{finger}_tip", size=[0.003, 0, 0])

    t1x = wrist.add_body(name=p + "thumb1x", pos=frame.pos(THUMB_CMC), quat=frame.quat_wxyz(_thumb_frame()))
    _massless_link(t1x)
    _hinge(spec, t1x, frame, p + "j_thumb1x", (1, 0, 0), THUMB_LIMITS["1x"], KP["t1x"])
    t1y = t1x.add_body(name=p + "thumb1y")
    _massless_link(t1y)
    _hinge(spec, t1y, frame, p + "j_thumb1y", (0, 1, 0), THUMB_LIMITS["1y"], KP["t1y"])
    t1z = t1y.add_body(name=p + "thumb1z")
    _hinge(spec, t1z, frame, p + "j_thumb1z", (0, 0, 1), THUMB_LIMITS["1z"], KP["t1z"])
    _capsule(t1z, frame, (0, 0, 0), (THUMB_LENGTHS[0], 0, 0), THUMB_RADII[0], rgba)
    t2y = t1z.add_body(name=p + "thumb2y", pos=frame.pos((THUMB_LENGTHS[0], 0, 0)))
    _massless_link(t2y)
    _hinge(spec, t2y, frame, p + "j_thumb2y", (0, 1, 0), THUMB_LIMITS["2y"], KP["t2y"])
    t2z = t2y.add_body(name=p + "thumb2z")
    _hinge(spec, t2z, frame, p + "j_thumb2z", (0, 0, 1), THUMB_LIMITS["2z"], KP["t2z"])
    _capsule(t2z, frame, (0, 0, 0), (THUMB_LENGTHS[1], 0, 0), THUMB_RADII[1], rgba)
    t3 = t2z.add_body(name=p + "thumb3", pos=frame.pos((THUMB_LENGTHS[1], 0, 0)))
    _hinge(spec, t3, frame, p + "j_thumb3", (0, 0, 1), THUMB_LIMITS["3"], KP["t3"])
    _capsule(t3, frame, (0, 0, 0), (THUMB_LENGTHS[2] - THUMB_RADII[2], 0, 0), THUMB_RADII[2], rgba)
    tip = t3.add_body(name=p + "thumb_tip", pos=frame.pos((THUMB_LENGTHS[2], 0, 0)))
    tip.add_site(name=p + "thumb_tip", size=[0.003, 0, 0])

    _set_gravcomp(wrist)
    return wrist


def _set_gravcomp(body: mujoco.MjsBody) -> None:
    """The floating wrist is gravity-compensated (DESIGN §2): every hand body carries its own weight."""
    body.gravcomp = 1.0
    for child in body.bodies:
        _set_gravcomp(child)


def _limits() -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for name in DOF_NAMES:
        body = name[2:]
        if body.startswith("thumb"):
            r = THUMB_LIMITS[body[len("thumb") :]]
        elif body.endswith("1y"):
            a = FINGER_GEOMETRY[body[:-2]].abduction
            r = (-a, a)
        else:
            finger = next(f for f in FINGERS if body.startswith(f))
            r = FINGER_LIMITS[body[len(finger) :]]
        lo.append(r[0])
        hi.append(r[1])
    return np.array(lo), np.array(hi)


@register_hand("mano")
def mano_hand(side: str) -> Hand:
    lo, hi = _limits()
    return Hand(
        name="mano",
        side=side,
        link_names=LINK_NAMES,
        dof_names=DOF_NAMES,
        tip_links=dict(TIP_LINKS),
        level1_links=LEVEL1_LINKS,
        level2_links=LEVEL2_LINKS,
        dof_lower=lo,
        dof_upper=hi,
        # flexion hinges: fingers 1z (MCP), 2 (PIP), 3 (DIP); thumb 1z, 2z, 3
        flexion_dofs=tuple(i for i, n in enumerate(DOF_NAMES) if n.endswith(("1z", "2", "3", "2z"))),
        builder=_build_mano,
    )


def standalone_hand_spec(side: str = "right") -> mujoco.MjSpec:
    """A spec holding only one hand (for tests and inspection)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0, 0, -9.81]
    mano_hand(side).build(spec)
    return spec
