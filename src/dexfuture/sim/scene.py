"""The bimanual tool-use scene: table, two hands, entity slots, egocentric camera (DESIGN §3).

:class:`Scene` compiles an ``MjSpec`` and keeps the index tables (body ids, qpos/dof addresses) that
state extraction, the kinematic demo player and the env use, so nothing else looks names up. Entity
slot 0 is the tool (right hand's entity), slot 1 the object (left hand's entity); further slots hold
extra entities, unused slots are masked out by ``entity_valid``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numba
import numpy as np

from dexfuture.geometry.rotations import quat_rotate, wxyz_to_xyzw, xyzw_to_wxyz
from dexfuture.geometry.sdf import KIND_CODE, sdf_point
from dexfuture.sim.camera import Camera, project_points
from dexfuture.sim.entities import BPS_DIM, NUM_ANCHORS, EntitySpec
from dexfuture.sim.hands import Hand, get_hand
from dexfuture.sim.structure import PAD_SUFFIX, Pads, pad_primitive

TABLE_TOP_Z = 0.70  # m, world z of the table surface
TABLE_HALF_EXTENTS = (0.40, 0.55, TABLE_TOP_Z / 2)
TABLE_CENTER = (0.10, 0.0, TABLE_TOP_Z / 2)
ENTITY_CONTYPE = 1
ENTITY_CONAFFINITY = 3  # entities touch entities, the table and hands
HAND_ENTITY_SLOT = (0, 1)  # right hand ↔ tool (slot 0), left hand ↔ object (slot 1)

# Head-mounted egocentric view: eyes 0.45 m behind and 0.55 m above the home wrists, looking down
# ~40° a little to the right (the right hand reaches further out, e.g. shear_paper_b). Chosen so every
# hand link and entity anchor of every task's demos stays ≥ 15 px inside a 224 px frame
# (tests/sim/test_framing.py); the old chest-height camera at (−0.30, 0, 1.08) lost raised hands.
DEFAULT_CAMERA = Camera(pos=(-0.45, 0.0, 1.25), look_at=(0.08, -0.075, 0.77), fovy_deg=55.0)
BACKDROP_BODY = "backdrop"  # static body holding the visual-only room walls (no contacts, no mass)
HOME_WRIST_POS = ((0.0, -0.18, TABLE_TOP_Z + 0.15), (0.0, 0.18, TABLE_TOP_Z + 0.15))


@dataclass(frozen=True)
class SceneConfig:
    hand: str = "mano"
    entity_slots: int = 4  # E_max
    camera: Camera = DEFAULT_CAMERA
    control_hz: float = 60.0
    physics_substeps: int = 4  # physics at 240 Hz (floor SR and tracking errors identical to 480 Hz)
    impratio: float = 10.0  # elliptic-cone impedance ratio: stiffer friction, less slip in grasps
    noslip_iterations: int = 1  # post-solve friction projection: less creep of held tools in grasps
    # wrist drive: "impedance" = each palm welded (soft equality) to a mocap goal pose, a Cartesian
    # impedance evaluated by MuJoCo at every physics step, like a position-controlled arm carrying the
    # hand; "wrench" = a free palm moved only by ``xfrc_applied`` (the DESIGN's wrist force/torque)
    wrist_drive: str = "impedance"
    wrist_time_constant: float = 0.02  # s, weld solref: stiffness of the impedance drive
    # physics steps that a kinematically written start pose is settled for (palms and entities held in
    # place while the fingers close on their targets), so a grasp starts with its contact force; without
    # it a tool held in the air at frame 0 falls before the squeeze builds up (0 = no settling)
    grasp_settle_steps: int = 24
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def physics_dt(self) -> float:
        return 1.0 / (self.control_hz * self.physics_substeps)

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz


_GEOM_TYPE = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    "mesh": mujoco.mjtGeom.mjGEOM_MESH,
}
SDF_PROXY_SUFFIX = "_sdf"  # invisible, non-colliding box standing in for a mesh part in analytic distance queries


WRIST_GOAL = "wrist_goal"  # mocap body the palm is welded to (impedance wrist drive)


def entity_body_name(slot: int, entity: EntitySpec) -> str:
    return f"ent{slot}_{entity.name}"


def build_spec(entities: Sequence[EntitySpec], config: SceneConfig, pads: Pads | None = None) -> mujoco.MjSpec:
    """Assemble the scene spec (hands at home pose, entities at the origin of their slots). ``pads`` (per slot,
    per primitive: pad geoms after it; :func:`dexfuture.sim.structure.pad_plan`) brings the scene to its
    task's one structure."""
    if len(entities) < 2 or entities[0].type != "tool" or entities[1].type != "object":
        raise ValueError("scene needs entities [tool, object, ...extra]: slot 0 = tool, slot 1 = object")
    if len(entities) > config.entity_slots:
        entities = entities[: config.entity_slots]  # paper: keep the first E_max entity specs
    spec = mujoco.MjSpec()
    spec.modelname = "dexfuture_bimanual"
    spec.compiler.degree = False  # every angle in dexfuture is in radians
    opt = spec.option
    opt.timestep = config.physics_dt
    opt.gravity = [0, 0, -9.81]
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = config.impratio
    opt.noslip_iterations = config.noslip_iterations
    spec.visual.quality.shadowsize = 0
    spec.visual.global_.offwidth = max(640, config.camera.width)
    spec.visual.global_.offheight = max(480, config.camera.height)

    world = spec.worldbody
    world.add_light(pos=[-0.3, 0.0, 2.0], dir=[0.3, 0.0, -1.0], castshadow=False, diffuse=[0.7, 0.7, 0.7])
    world.add_light(pos=[0.6, -0.8, 1.6], dir=[-0.4, 0.6, -0.8], castshadow=False, diffuse=[0.35, 0.35, 0.35])
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1], rgba=[0.35, 0.37, 0.40, 1],
        contype=ENTITY_CONTYPE, conaffinity=ENTITY_CONAFFINITY,
    )  # fmt: skip
    world.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(TABLE_CENTER), size=list(TABLE_HALF_EXTENTS),
        rgba=[0.30, 0.42, 0.55, 1], friction=[0.8, 0.005, 0.0001],
        contype=ENTITY_CONTYPE, conaffinity=ENTITY_CONAFFINITY,
    )  # fmt: skip
    cam = config.camera
    world.add_camera(name="ego", pos=list(cam.pos), quat=cam.mujoco_quat_wxyz(), fovy=cam.fovy_deg)

    if config.wrist_drive not in ("impedance", "wrench"):
        raise ValueError(f"SceneConfig.wrist_drive must be 'impedance' or 'wrench', got {config.wrist_drive!r}")
    for side, home in zip(("right", "left"), HOME_WRIST_POS):
        hand = get_hand(config.hand, side)
        hand.build(spec, pos=home)
        if config.wrist_drive == "impedance":
            world.add_body(name=hand.prefix + WRIST_GOAL, mocap=True, pos=list(home))
            weld = spec.add_equality(
                type=mujoco.mjtEq.mjEQ_WELD, name1=hand.prefix + WRIST_GOAL, name2=hand.body(0),
                objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[config.wrist_time_constant, 1.0],
            )  # fmt: skip
            weld.data[:] = 0.0
            weld.data[6] = 1.0  # relative pose = identity: the goal *is* the palm frame
            weld.data[10] = 1.0  # torque scale

    for slot, ent in enumerate(entities):
        body = world.add_body(name=entity_body_name(slot, ent), pos=[0.1 + 0.1 * slot, 0.0, TABLE_TOP_Z + 0.2])
        body.add_freejoint(name=entity_body_name(slot, ent) + "_free")
        vols = np.array([p.volume() for p in ent.primitives])
        for i, (prim, vol) in enumerate(zip(ent.primitives, vols)):
            geom_name = f"{entity_body_name(slot, ent)}_g{i}"
            kwargs = {}
            if prim.kind == "mesh":
                spec.add_mesh(name=geom_name, uservert=np.asarray(prim.vertices, float).ravel().tolist())
                kwargs["meshname"] = geom_name
                body.add_geom(
                    name=geom_name + SDF_PROXY_SUFFIX, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(prim.size),
                    pos=list(prim.pos), quat=xyzw_to_wxyz(np.asarray(prim.quat)).tolist(), rgba=[0, 0, 0, 0],
                    group=5, contype=0, conaffinity=0, mass=0.0, density=0.0,
                )  # fmt: skip
            else:
                kwargs["size"] = list(prim.size) + [0.0] * (3 - len(prim.size))
            body.add_geom(
                name=geom_name,
                type=_GEOM_TYPE[prim.kind],
                pos=list(prim.pos),
                quat=xyzw_to_wxyz(np.asarray(prim.quat)).tolist(),
                rgba=list(prim.rgba),
                mass=float(ent.mass * vol / vols.sum()),
                friction=[ent.friction, 0.005, 0.0001],
                contype=ENTITY_CONTYPE,
                conaffinity=ENTITY_CONAFFINITY,
                condim=4,
                **kwargs,
            )
            for j in range(pads[slot][i] if pads is not None and slot < len(pads) else 0):
                pad = pad_primitive(ent, prim.kind)
                body.add_geom(
                    name=f"{geom_name}{PAD_SUFFIX}{j}", type=_GEOM_TYPE[pad.kind],
                    size=list(pad.size) + [0.0] * (3 - len(pad.size)), pos=list(pad.pos), rgba=list(pad.rgba),
                    mass=0.0, density=0.0, friction=[ent.friction, 0.005, 0.0001], contype=ENTITY_CONTYPE,
                    conaffinity=ENTITY_CONAFFINITY, condim=4,
                )  # fmt: skip
    _add_backdrop(spec)
    return spec


def _add_backdrop(spec: mujoco.MjSpec) -> None:
    """Room walls behind and beside the table, so no camera ray ends in black void.

    Visual only: contype = conaffinity = 0 and zero mass, on a static body appended after every other
    body, so the ids of all existing bodies and geoms are unchanged and physics is bit-identical. The
    walls are emissive (flat, bright without the spot lights reaching them) and non-reflective."""
    spec.add_material(name="backdrop_wall", rgba=[0.80, 0.78, 0.74, 1], emission=0.45, specular=0.0, shininess=0.0)
    spec.add_material(name="backdrop_floor", rgba=[0.55, 0.52, 0.48, 1], emission=0.5, specular=0.0, shininess=0.0)
    body = spec.worldbody.add_body(name=BACKDROP_BODY)
    x_back, y_side, half_h = 1.6, 1.8, 1.5  # m: wall positions (table spans x −0.30..0.50, y ±0.55)
    walls = {
        "back": ([x_back, 0.0, half_h], [0.02, y_side, half_h]),
        "right": ([(x_back - 1.0) / 2, -y_side, half_h], [(x_back + 1.0) / 2, 0.02, half_h]),
        "left": ([(x_back - 1.0) / 2, y_side, half_h], [(x_back + 1.0) / 2, 0.02, half_h]),
    }
    # a lighter floor just above the physics floor plane (which, unlit beside the table, reads as black)
    walls["floor"] = ([(x_back - 1.0) / 2, 0.0, 0.002], [(x_back + 1.0) / 2, y_side, 0.001])
    for name, (pos, size) in walls.items():
        body.add_geom(
            name=f"backdrop_{name}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size,
            material="backdrop_floor" if name == "floor" else "backdrop_wall",
            contype=0, conaffinity=0, mass=0.0, density=0.0,
        )  # fmt: skip


class Scene:
    """A compiled scene plus the index tables used to read and write its state.

    Arrays indexed by hand have a leading axis of 2 (right, left).
    """

    def __init__(self, entities: Sequence[EntitySpec], config: SceneConfig | None = None, pads: Pads | None = None):
        self.config = config or SceneConfig()
        self.entities = list(entities)[: self.config.entity_slots]
        self.pads = pads  # pad geoms of the task's one structure (None: the entities' own layout)
        self.spec = build_spec(self.entities, self.config, pads)
        self.model = self.spec.compile()
        m = self.model
        self.hands: tuple[Hand, Hand] = (get_hand(self.config.hand, "right"), get_hand(self.config.hand, "left"))
        self.link_body_ids = np.array([[m.body(h.body(i)).id for i in range(h.num_links)] for h in self.hands])
        self.wrist_body_ids = self.link_body_ids[:, 0].copy()
        free = [m.joint(h.prefix + "wrist") for h in self.hands]
        self.wrist_qpos_adr = np.array([j.qposadr[0] for j in free])
        self.wrist_dof_adr = np.array([j.dofadr[0] for j in free])
        self.joint_qpos_adr = np.array(
            [[m.joint(h.joint(i)).qposadr[0] for i in range(h.num_dofs)] for h in self.hands]
        )
        self.joint_dof_adr = np.array([[m.joint(h.joint(i)).dofadr[0] for i in range(h.num_dofs)] for h in self.hands])
        self.actuator_ids = np.array([[m.actuator(h.joint(i)).id for i in range(h.num_dofs)] for h in self.hands])
        self.hand_body_ids = [self._subtree(b) for b in self.wrist_body_ids]
        self.wrist_goal_mocap_ids = None
        self.wrist_weld_ids = None
        if self.config.wrist_drive == "impedance":
            goals = [m.body(h.prefix + WRIST_GOAL).id for h in self.hands]
            self.wrist_goal_mocap_ids = np.array([m.body_mocapid[b] for b in goals])
            self.wrist_weld_ids = np.array([next(e for e in range(m.neq) if m.eq_obj1id[e] == b) for b in goals])

        n_ent = len(self.entities)
        self.entity_body_ids = np.array([m.body(entity_body_name(s, e)).id for s, e in enumerate(self.entities)])
        ent_free = [m.joint(entity_body_name(s, e) + "_free") for s, e in enumerate(self.entities)]
        self.entity_qpos_adr = np.array([j.qposadr[0] for j in ent_free])
        self.entity_dof_adr = np.array([j.dofadr[0] for j in ent_free])
        proxy = np.array([(m.geom(g).name or "").endswith(SDF_PROXY_SUFFIX) for g in range(m.ngeom)], bool)
        mesh = m.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        # colliding geoms (contacts, exact distances) and the analytic stand-ins (fingertip distances)
        self.entity_geom_ids = [np.flatnonzero((m.geom_bodyid == b) & ~proxy) for b in self.entity_body_ids]
        self.entity_sdf_geom_ids = [np.flatnonzero((m.geom_bodyid == b) & ~mesh) for b in self.entity_body_ids]

        e_max = self.config.entity_slots
        self.entity_valid = np.zeros(e_max, bool)
        self.entity_valid[:n_ent] = True
        self.entity_type = np.zeros(e_max, np.int8)
        self.entity_bps = np.zeros((e_max, BPS_DIM), np.float32)
        self.entity_anchors_local = np.zeros((e_max, NUM_ANCHORS, 3), np.float32)
        self.entity_mass = np.zeros(e_max, np.float32)
        for s, e in enumerate(self.entities):
            self.entity_type[s] = e.type_index
            self.entity_bps[s] = e.bps()
            self.entity_anchors_local[s] = e.anchors()
            self.entity_mass[s] = m.body_subtreemass[self.entity_body_ids[s]]
        self.hand_bps = self.entity_bps[list(HAND_ENTITY_SLOT)]  # (2, 128)
        self._tip_body_ids = np.concatenate(
            [self.link_body_ids[h, list(hand.tip_indices)] for h, hand in enumerate(self.hands)]
        )
        own = [(self.entity_sdf_geom_ids[s], h) for h, s in enumerate(HAND_ENTITY_SLOT) if s < n_ent]
        self._tip_query = (
            np.concatenate([g for g, _ in own]).astype(np.intp) if own else np.zeros(0, np.intp),
            np.concatenate([np.full(len(g), h) for g, h in own]) if own else np.zeros(0, int),
        )
        self._tip_geom_kind = geom_kind_codes(m, self._tip_query[0])  # SDF kind of each of those geoms
        self.intrinsics = self.config.camera.intrinsics
        self.extrinsics = self.config.camera.extrinsics

    def _subtree(self, root: int) -> np.ndarray:
        m = self.model
        ids = [b for b in range(m.nbody) if b == root or self._is_descendant(b, root)]
        return np.array(ids)

    def _is_descendant(self, b: int, root: int) -> bool:
        while b > 0:
            b = self.model.body_parentid[b]
            if b == root:
                return True
        return False

    def entity_geoms(self, slot: int) -> np.ndarray:
        """Geom ids of the entity in ``slot``."""
        return self.entity_geom_ids[slot]

    @property
    def num_entities(self) -> int:
        return len(self.entities)

    # ---- writing a kinematic configuration ---------------------------------------------------
    def set_configuration(
        self,
        data: mujoco.MjData,
        *,
        wrist_pos: np.ndarray,
        wrist_quat: np.ndarray,
        joint_pos: np.ndarray,
        entity_pos: np.ndarray,
        entity_quat: np.ndarray,
        forward: bool = True,
    ) -> None:
        """Write a pose into ``data.qpos`` and zero velocities. Shapes: wrist_pos (2,3), wrist_quat
        (2,4) xyzw, joint_pos (2,22) rad, entity_pos (n_ent,3), entity_quat (n_ent,4) xyzw."""
        q = data.qpos
        for h in range(2):
            a = self.wrist_qpos_adr[h]
            q[a : a + 3] = wrist_pos[h]
            q[a + 3 : a + 7] = xyzw_to_wxyz(np.asarray(wrist_quat[h]))
            q[self.joint_qpos_adr[h]] = joint_pos[h]
        if self.wrist_goal_mocap_ids is not None:  # the impedance drive holds the pose just written
            self.set_wrist_goal(data, wrist_pos, wrist_quat)
        for e in range(self.num_entities):
            a = self.entity_qpos_adr[e]
            q[a : a + 3] = entity_pos[e]
            q[a + 3 : a + 7] = xyzw_to_wxyz(np.asarray(entity_quat[e]))
        data.qvel[:] = 0.0
        if forward:
            mujoco.mj_forward(self.model, data)
        else:
            mujoco.mj_kinematics(self.model, data)

    def set_wrist_goal(self, data: mujoco.MjData, pos: np.ndarray, quat: np.ndarray) -> None:
        """Impedance drive: goal pose of both palms, pos (2, 3) m world, quat (2, 4) xyzw."""
        if self.wrist_goal_mocap_ids is None:
            raise ValueError("set_wrist_goal needs SceneConfig(wrist_drive='impedance')")
        data.mocap_pos[self.wrist_goal_mocap_ids] = pos
        data.mocap_quat[self.wrist_goal_mocap_ids] = xyzw_to_wxyz(np.asarray(quat))

    # ---- reading state ------------------------------------------------------------------------
    def read_pose(self, data: mujoco.MjData, anchors: bool = True) -> dict[str, np.ndarray]:
        """Positions/orientations after kinematics (no velocities) — the part that needs no history."""
        e_max = self.config.entity_slots
        n = self.num_entities
        entity_pos = np.zeros((e_max, 3))
        entity_quat = np.tile([0.0, 0.0, 0.0, 1.0], (e_max, 1))
        entity_pos[:n] = data.xpos[self.entity_body_ids]
        entity_quat[:n] = wxyz_to_xyzw(data.xquat[self.entity_body_ids])
        link_pos = data.xpos[self.link_body_ids]  # (2, 28, 3)
        out = {
            "wrist_pos": link_pos[:, 0].copy(),
            "wrist_quat": wxyz_to_xyzw(data.xquat[self.wrist_body_ids]),
            "joint_pos": data.qpos[self.joint_qpos_adr].copy(),
            "link_pos": link_pos.copy(),
            "entity_pos": entity_pos,
            "entity_quat": entity_quat,
        }
        if anchors:
            out["anchor_pos"] = quat_rotate(entity_quat[:, None], self.entity_anchors_local) + entity_pos[:, None]
        return out

    def read_velocities(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Exact world-frame velocities from the simulator (links via the spatial velocity ``cvel``)."""
        m = self.model
        cvel = data.cvel  # (nbody, 6): [ω, v] at subtree_com of each body's root, world orientation
        ids = self.link_body_ids
        root = m.body_rootid[ids]
        omega = cvel[ids, :3]
        v = cvel[ids, 3:] + np.cross(omega, data.xpos[ids] - data.subtree_com[root])
        e_max = self.config.entity_slots
        n = self.num_entities
        ent_lin = np.zeros((e_max, 3))
        ent_ang = np.zeros((e_max, 3))
        eids = self.entity_body_ids
        ent_ang[:n] = cvel[eids, :3]
        ent_lin[:n] = cvel[eids, 3:] + np.cross(cvel[eids, :3], data.xpos[eids] - data.subtree_com[m.body_rootid[eids]])
        return {
            "wrist_lin_vel": v[:, 0].copy(),
            "wrist_ang_vel": omega[:, 0].copy(),
            "joint_vel": data.qvel[self.joint_dof_adr].copy(),
            "link_vel": v,
            "entity_lin_vel": ent_lin,
            "entity_ang_vel": ent_ang,
        }

    def scene_frame(self, data: mujoco.MjData, intrinsics: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The structured frame a predictor reads (:data:`dexfuture.target_source.SCENE_FRAME_FIELDS`) from the
        simulator state: poses and exact velocities of the links and of every entity slot (padding slots at
        the origin, identity, at rest), anchors, their projections into the egocentric camera (``intrinsics``
        (3, 3) of the image the uv refer to; the scene camera's by default), fingertip → entity distances.
        float32, the dataset's names and units."""
        pose = self.read_pose(data)
        vel = self.read_velocities(data)
        k = self.intrinsics if intrinsics is None else intrinsics

        def project(points_world: np.ndarray) -> np.ndarray:
            return project_points(points_world, k, self.extrinsics)

        frame = {
            "link_pos": pose["link_pos"], "link_vel": vel["link_vel"], "link_uv": project(pose["link_pos"]),
            "wrist_quat": pose["wrist_quat"], "wrist_ang_vel": vel["wrist_ang_vel"], "joint_pos": pose["joint_pos"],
            "tip_entity_dist": self.tip_entity_distances(data),
            "entity_pos": pose["entity_pos"], "entity_quat": pose["entity_quat"],
            "entity_lin_vel": vel["entity_lin_vel"], "entity_ang_vel": vel["entity_ang_vel"],
            "entity_uv": project(pose["entity_pos"]),
            "anchor_pos": pose["anchor_pos"], "anchor_uv": project(pose["anchor_pos"]),
        }  # fmt: skip
        return {k: np.asarray(v, np.float32) for k, v in frame.items()}

    def scene_entities(self) -> dict[str, np.ndarray]:
        """Per-episode entity fields (:data:`dexfuture.target_source.SCENE_ENTITY_FIELDS`) of this scene."""
        return {"entity_valid": self.entity_valid.copy(), "entity_type": self.entity_type.copy(),
                "entity_bps": self.entity_bps.copy()}  # fmt: skip

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) → egocentric pixel coordinates (..., 2)."""
        return project_points(points_world, self.intrinsics, self.extrinsics)

    def tip_entity_distances(self, data: mujoco.MjData, max_dist: float = 0.5) -> np.ndarray:
        """Distance (m) from each fingertip (thumb..pinky) to the surface of its hand's entity → (2, 5):
        :func:`tip_entity_distances` for this one scene."""
        geoms, owner = self._tip_query
        return tip_entity_distances(
            data.xpos[self._tip_body_ids].reshape(1, 2, 5, 3), data.geom_xpos[geoms][None],
            data.geom_xmat[geoms].reshape(1, -1, 3, 3), self._tip_geom_kind[None], self.model.geom_size[geoms][None],
            owner[None], max_dist,
        )[0]  # fmt: skip

    def render_camera(self) -> str:
        return "ego"


def tip_entity_distances(
    tips: np.ndarray,
    geom_pos: np.ndarray,
    geom_rot: np.ndarray,
    geom_kind: np.ndarray,
    geom_size: np.ndarray,
    geom_owner: np.ndarray,
    max_dist: float,
) -> np.ndarray:
    """Distance (m) from each fingertip to the surface of its hand's entity, for a batch of scenes → (N, 2, 5).

    ``tips (N, 2, 5, 3)`` world fingertip positions (hand, thumb..pinky); per scene the primitive geoms of
    the hands' entities, padded to ``G``: world ``geom_pos (N, G, 3)``, ``geom_rot (N, G, 3, 3)``,
    ``geom_kind (N, G)`` SDF kind codes (:func:`geom_kind_codes`), MuJoCo ``geom_size (N, G, 3)``,
    ``geom_owner (N, G)`` the hand whose entity the geom belongs to (−1 = padding). Each geom is measured
    from its own hand's five tips, analytically (negative inside → clipped at 0; ``max_dist`` where a hand
    has no entity). The env's batched reader and :meth:`Scene.tip_entity_distances` both call this
    compiled kernel (one loop over envs, hands, tips and geoms: ~12× the NumPy formulation for 16 envs)."""
    return _tip_entity_distances(
        np.ascontiguousarray(tips, np.float64), np.ascontiguousarray(geom_pos, np.float64),
        np.ascontiguousarray(geom_rot, np.float64), np.ascontiguousarray(geom_kind, np.int64),
        np.ascontiguousarray(geom_size, np.float64), np.ascontiguousarray(geom_owner, np.int64), float(max_dist),
    )  # fmt: skip


@numba.njit(cache=True)
def _tip_entity_distances(tips, geom_pos, geom_rot, geom_kind, geom_size, geom_owner, max_dist):
    n, g = geom_owner.shape
    out = np.full((n, 2, 5), max_dist)
    for e in range(n):
        for h in range(2):
            for k in range(5):
                nearest, found = np.inf, False
                for j in range(g):
                    if geom_owner[e, j] != h:
                        continue
                    found = True
                    d0 = tips[e, h, k, 0] - geom_pos[e, j, 0]
                    d1 = tips[e, h, k, 1] - geom_pos[e, j, 1]
                    d2 = tips[e, h, k, 2] - geom_pos[e, j, 2]
                    r = geom_rot[e, j]  # local = R^T (p − c)
                    x = d0 * r[0, 0] + d1 * r[1, 0] + d2 * r[2, 0]
                    y = d0 * r[0, 1] + d1 * r[1, 1] + d2 * r[2, 1]
                    z = d0 * r[0, 2] + d1 * r[1, 2] + d2 * r[2, 2]
                    s = geom_size[e, j]
                    nearest = min(nearest, sdf_point(geom_kind[e, j], x, y, z, s[0], s[1], s[2]))
                if found:
                    out[e, h, k] = min(max(nearest, 0.0), max_dist)
    return out


_MJ_GEOM_KIND = {int(getattr(mujoco.mjtGeom, f"mjGEOM_{kind.upper()}")): code for kind, code in KIND_CODE.items()}


def geom_kind_codes(model: mujoco.MjModel, geoms: np.ndarray) -> np.ndarray:
    """SDF kind codes (:data:`dexfuture.geometry.sdf.KIND_CODE`) of MuJoCo geoms; a geom type without an
    analytic SDF (mesh, plane, …) is a ValueError naming it."""
    types = model.geom_type[np.asarray(geoms, dtype=np.intp)]
    bad = sorted({int(t) for t in types} - set(_MJ_GEOM_KIND))
    if bad:
        names = [mujoco.mjtGeom(t).name for t in bad]
        raise ValueError(f"geom types {names} have no analytic distance (supported: {', '.join(KIND_CODE)})")
    return np.array([_MJ_GEOM_KIND[int(t)] for t in types], dtype=np.int64)
