"""Actuation and stepping of the bimanual scene at the control rate.

Per hand: 22 finger joint position targets (rad) and a wrist command. The palm is a gravity-compensated
free body (``gravcomp`` on every hand body) driven in one of two ways (``SceneConfig.wrist_drive``):

- ``"impedance"`` (default): the palm is welded by a soft equality constraint to a mocap goal pose —
  a Cartesian impedance (time constant ``wrist_time_constant``, critically damped) that MuJoCo
  evaluates at every physics step, like a position-controlled arm carrying the hand. The command is
  the goal pose; :func:`drive_wrench` reads back the wrench the drive applies.
- ``"wrench"``: the command is a wrist force/torque (world frame, N and N·m) in ``xfrc_applied``,
  held for the control step (:func:`wrist_pd_wrench` is a PD helper for it).

:class:`BatchedSim` steps N independent scenes with a thread pool; MuJoCo releases the GIL inside
``mj_step``, so the physics of different envs runs in parallel on the available cores.
"""

from __future__ import annotations

import itertools
import os
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

from dexfuture.geometry.rotations import quat_conj, quat_mul, quat_rotate, quat_to_axis_angle, wxyz_to_xyzw
from dexfuture.sim.scene import Scene

# rad added to every flexion angle of a reference when it is driven in physics (the env and the PD floor
# both use it). 0: the demos' holding grasps already press past contact by what their grip needs
# (data/demos/grasp.py: press_fingers), and a uniform squeeze drives fingers that touch nothing into the
# tool or the table (at 0.15 rad: fingers 7-8 mm inside tools, tens of N on a 60 g pair of scissors).
GRASP_SQUEEZE = 0.0


def apply_controls(scene: Scene, data: mujoco.MjData, finger_targets: np.ndarray, wrist_wrench: np.ndarray) -> None:
    """Write finger targets (2, 22) rad into ``ctrl`` and wrist wrenches (2, 6) [force, torque] into
    ``xfrc_applied`` of the palms."""
    data.ctrl[scene.actuator_ids.reshape(-1)] = np.asarray(finger_targets).reshape(-1)
    data.xfrc_applied[scene.wrist_body_ids] = wrist_wrench


def control_step(
    scene: Scene,
    data: mujoco.MjData,
    finger_targets: np.ndarray,
    *,
    wrist_wrench: np.ndarray | None = None,
    wrist_goal: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """One control step of one scene: finger targets (2, 22) and either a wrench (2, 6) held for the
    step or the impedance goal (pos (2, 3), quat (2, 4) xyzw), then ``physics_substeps`` physics steps
    and the kinematics sync (state reads after it describe the new state)."""
    if wrist_goal is not None:
        scene.set_wrist_goal(data, *wrist_goal)
    apply_controls(scene, data, finger_targets, _NO_WRENCH if wrist_wrench is None else wrist_wrench)
    mujoco.mj_step(scene.model, data, scene.config.physics_substeps)
    sync_kinematics(scene.model, data)


_NO_WRENCH = np.zeros((2, 6))


def settle_grasp(scene: Scene, data: mujoco.MjData, finger_targets: np.ndarray, physics_steps: int) -> None:
    """Pre-load the grasps of a pose just written kinematically (``Scene.set_configuration``).

    A kinematic pose has no contact forces, and a reference whose holding grasp presses past contact
    has its fingers inside the tool. Here, first, every finger sunk into an entity is opened until it
    touches (:func:`open_penetrating_fingers`); then the fingers close on ``finger_targets`` (2, 22)
    rad for ``physics_steps`` physics steps while both palms are held at the written pose (their free
    joints reset after each step). The entities are free, under gravity: the fingers meet tools that
    push back with their real inertia and stop on their surfaces, and a held tool settles into its
    grip (a millimetre or a few) or, if the grip cannot hold it, starts to fall. The entities stay
    where they settled. (Holding them at the written pose by resetting it after every step let the
    fingers sink into light tools, each step the tool gave way and was put back: fingers 7–8 mm deep in
    a scissor blade; carrying their weight instead pushed tools held against gravity out of the grip.)
    Afterwards all velocities are zero and the poses (``xpos``/``xmat``) are current; the caller sets
    the start velocities and runs ``mj_forward``."""
    if physics_steps <= 0:
        return
    m = scene.model
    open_penetrating_fingers(scene, data)
    held = [slice(a, a + 7) for a in scene.wrist_qpos_adr]
    held_dofs = np.concatenate([np.arange(a, a + 6) for a in scene.wrist_dof_adr])
    pose = data.qpos.copy()
    data.ctrl[scene.actuator_ids.reshape(-1)] = np.asarray(finger_targets).reshape(-1)
    for _ in range(physics_steps):
        mujoco.mj_step(m, data)
        for s in held:
            data.qpos[s] = pose[s]
        data.qvel[held_dofs] = 0.0
    data.qvel[:] = 0.0
    mujoco.mj_kinematics(m, data)


def squeezed_fingers(scene: Scene, joint_pos: np.ndarray, squeeze: float = GRASP_SQUEEZE) -> np.ndarray:
    """Finger targets (2, 22) rad that drive reference joint angles ``joint_pos`` (2, 22): the flexion
    joints closed by ``squeeze`` rad, clipped to the joint limits."""
    lo, hi = (np.stack([getattr(h, k) for h in scene.hands]) for k in ("dof_lower", "dof_upper"))
    return np.clip(np.asarray(joint_pos) + squeeze * np.stack([h.flexion_mask for h in scene.hands]), lo, hi)


def settle_reference_frame(
    scene: Scene, data: mujoco.MjData, frames: Mapping, t: int, finger_targets: np.ndarray, *, forward: bool = False
) -> None:
    """Reference frame ``t`` of ``frames`` (wrist poses, joint angles, entity poses) written into ``data``
    and its grasps settled onto ``finger_targets`` (:func:`settle_grasp`): how the env and the floor
    start an episode. Velocities are zero afterwards; the caller sets its own and runs ``mj_forward``."""
    n = scene.num_entities
    scene.set_configuration(
        data, wrist_pos=frames["wrist_pos"][t], wrist_quat=frames["wrist_quat"][t],
        joint_pos=frames["joint_pos"][t], entity_pos=frames["entity_pos"][t, :n],
        entity_quat=frames["entity_quat"][t, :n], forward=forward,
    )  # fmt: skip
    settle_grasp(scene, data, finger_targets, scene.config.grasp_settle_steps)


_CLEAR_DEPTH = 0.001  # m: a finger deeper than this inside an entity is moved out before the settling
_CLEAR_STEP = 0.01  # rad per iteration on each flexion joint proximal to a penetrating phalanx


def open_penetrating_fingers(scene: Scene, data: mujoco.MjData, max_iterations: int = 40) -> None:
    """Move every finger whose phalanges are inside an entity out of it, a little at a time, until none
    is deeper than ``_CLEAR_DEPTH``: a reference whose holding grasp presses past contact would otherwise
    start the simulation with fingers sunk into the tool. The flexion joints proximal to a penetrating
    phalanx open by ``_CLEAR_STEP`` per iteration, or close if opening took that finger deeper (a
    contact on the back of the finger, like the index under a mug handle's arm). ``data``'s kinematics
    are current afterwards."""
    m = scene.model
    body_hand = np.full(m.nbody, -1)
    for h, ids in enumerate(scene.hand_body_ids):
        body_hand[ids] = h
    body_hand[scene.wrist_body_ids] = -1  # the palms are placed by the wrist, not by finger joints
    ent_geom = np.zeros(m.ngeom, bool)
    for s in range(scene.num_entities):
        ent_geom[scene.entity_geoms(s)] = True
    flex_qpos = {
        int(a) for h, hand in enumerate(scene.hands) for a in scene.joint_qpos_adr[h][hand.flexion_mask.astype(bool)]
    }
    lower = {int(a): lo for h, hand in enumerate(scene.hands) for a, lo in zip(scene.joint_qpos_adr[h], hand.dof_lower)}
    upper = {int(a): hi for h, hand in enumerate(scene.hands) for a, hi in zip(scene.joint_qpos_adr[h], hand.dof_upper)}
    direction: dict[int, float] = {}  # finger (its first flexion joint's qpos address) → −1 open, +1 close
    last_depth: dict[int, float] = {}
    for _ in range(max_iterations):
        depth = _finger_depths(m, data, body_hand, ent_geom, flex_qpos)
        if not depth:
            break
        for chain, (d, joints) in depth.items():
            if chain in last_depth and d > last_depth[chain] + 1e-5:
                direction[chain] = -direction.get(chain, -1.0)  # that made it deeper: go the other way
            last_depth[chain] = d
            sign = direction.setdefault(chain, -1.0)
            for a in joints:
                data.qpos[a] = np.clip(data.qpos[a] + sign * _CLEAR_STEP, lower[a], upper[a])
    mujoco.mj_kinematics(m, data)


def _finger_depths(m, data, body_hand, ent_geom, flex_qpos) -> dict[int, tuple[float, list[int]]]:
    """{finger: (deepest penetration m of its phalanges into an entity, qpos addresses of its flexion
    joints proximal to them)} for fingers deeper than ``_CLEAR_DEPTH``; a finger is keyed by the qpos
    address of its most proximal flexion joint."""
    mujoco.mj_kinematics(m, data)
    mujoco.mj_collision(m, data)
    n = data.ncon
    g1, g2, dist = data.contact.geom1[:n], data.contact.geom2[:n], data.contact.dist[:n]
    out: dict[int, tuple[float, list[int]]] = {}
    for a, b, d in zip(g1, g2, dist):
        if d >= -_CLEAR_DEPTH:
            continue
        for hand_geom, other in ((a, b), (b, a)):
            body = int(m.geom_bodyid[hand_geom])
            if body_hand[body] < 0 or not ent_geom[other]:
                continue
            joints = []
            while body > 0 and body_hand[body] >= 0:
                for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
                    if int(m.jnt_qposadr[j]) in flex_qpos:
                        joints.append(int(m.jnt_qposadr[j]))
                body = int(m.body_parentid[body])
            if joints:
                key = min(joints)
                prev = out.get(key, (0.0, []))
                out[key] = (max(prev[0], -float(d)), sorted(set(prev[1]) | set(joints)))
    return out


@dataclass(frozen=True)
class WristPDGains:
    """Critically-damped-ish PD on the wrist pose; gains sized for a 0.3 kg hand holding ≤ 0.3 kg."""

    kp_pos: float = 300.0  # N/m
    kd_pos: float = 20.0  # N·s/m
    kp_rot: float = 3.0  # N·m/rad
    kd_rot: float = 0.12  # N·m·s/rad
    max_force: float = 40.0  # N
    max_torque: float = 2.0  # N·m


def wrist_pd_wrench(
    scene: Scene,
    data: mujoco.MjData,
    ref_pos: np.ndarray,
    ref_quat: np.ndarray,
    ref_lin_vel: np.ndarray,
    ref_ang_vel: np.ndarray,
    gains: WristPDGains = WristPDGains(),
) -> np.ndarray:
    """PD wrench (2, 6) driving each wrist towards its reference pose/velocity (world frame)."""
    # read the free joints directly: exact at every substep (xpos lags one step behind mj_step)
    q = np.stack([data.qpos[a : a + 7] for a in scene.wrist_qpos_adr])
    pos = q[:, :3]
    quat = wxyz_to_xyzw(q[:, 3:])
    dofs = scene.wrist_dof_adr
    lin_vel = np.stack([data.qvel[a : a + 3] for a in dofs])
    ang_vel = quat_rotate(quat, np.stack([data.qvel[a + 3 : a + 6] for a in dofs]))
    rot_err = quat_to_axis_angle(quat_mul(ref_quat, quat_conj(quat)))
    force = gains.kp_pos * (ref_pos - pos) + gains.kd_pos * (ref_lin_vel - lin_vel)
    torque = gains.kp_rot * rot_err + gains.kd_rot * (ref_ang_vel - ang_vel)
    force = _clip_norm(force, gains.max_force)
    torque = _clip_norm(torque, gains.max_torque)
    return np.concatenate([force, torque], axis=-1)


def drive_wrench(scene: Scene, data: mujoco.MjData) -> np.ndarray:
    """Wrench (2, 6) [force N, torque N·m] the impedance drive applies to each palm now: the forces of the
    weld rows (translation rows in the world frame, rotation rows in the weld's own frame — magnitudes
    are what the power penalty uses). Zeros where the scene has no impedance drive."""
    if scene.wrist_goal_mocap_ids is None:
        return np.zeros((2, 6))
    return weld_forces(data, scene.wrist_weld_ids, only_welds=scene.model.neq == 2)


_WELD_ROWS = 6  # constraint rows of one weld (3 translation + 3 rotation)
_EQUALITY = mujoco.mjtConstraint.mjCNSTR_EQUALITY


def weld_forces(data: mujoco.MjData, weld_ids: np.ndarray, *, only_welds: bool = False) -> np.ndarray:
    """(2, 6) constraint forces of the two wrist welds ``weld_ids``. With ``only_welds`` (the model's only
    equality constraints are these two) the rows are read directly: MuJoCo puts equality rows first, in
    equality order, so they are rows 0..11; otherwise they are looked up by constraint id."""
    if data.nefc == 0:
        return np.zeros((2, 6))
    n = 2 * _WELD_ROWS
    if only_welds and data.nefc >= n and data.efc_type[n - 1] == _EQUALITY:
        # the model's two equalities are the welds, so ``weld_ids`` is a permutation of (0, 1): weld h's rows
        # are block weld_ids[h]
        return data.efc_force[:n].reshape(2, 6)[np.asarray(weld_ids)]
    out = np.zeros((2, 6))
    rows = np.flatnonzero(data.efc_type[: data.nefc] == _EQUALITY)
    for h, eq in enumerate(weld_ids):
        r = rows[data.efc_id[rows] == eq]
        if len(r) == _WELD_ROWS:
            out[h] = data.efc_force[r]
    return out


def _clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, max_norm / np.maximum(n, 1e-9))


def sync_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Recompute poses and spatial velocities for the current qpos/qvel.

    ``mj_step`` integrates *after* computing kinematics, so right after it ``xpos``/``cvel`` describe
    the previous physics step; call this before reading state for observations or metrics."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_comVel(model, data)


MAX_SPEED = 500.0  # m/s or rad/s on any DoF: beyond it the simulation has exploded
_DIVERGED_WARNINGS = np.array([int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                                mujoco.mjtWarning.mjWARN_BADQACC)])  # fmt: skip


def take_divergence(data: mujoco.MjData) -> bool:
    """True if MuJoCo found the simulation diverged since the last call (NaN/huge qpos, qvel or qacc) and,
    as it does, silently reset ``data`` to the model's default pose; the warning counters are cleared."""
    counts = data.warning.number  # a view of the warning counters
    hit = bool(counts[_DIVERGED_WARNINGS].any())
    if hit:
        counts[_DIVERGED_WARNINGS] = 0
    return hit


def is_unstable(data: mujoco.MjData, max_speed: float = MAX_SPEED) -> bool:
    """True if the state has NaN/inf or absurd velocities (> ``max_speed`` on any DoF), or MuJoCo reset a
    diverged simulation since the last check (:func:`take_divergence`: the state looks finite again)."""
    return bool(
        take_divergence(data)
        or not np.all(np.isfinite(data.qpos))
        or not np.all(np.isfinite(data.qvel))
        or np.abs(data.qvel).max() > max_speed
    )


def check_wrist_command(wrist_wrench, wrist_goal) -> None:
    """A batched step takes exactly one wrist command: wrenches (wrench drive) or goal poses (impedance drive)."""
    if (wrist_wrench is None) == (wrist_goal is None):
        raise ValueError("pass exactly one of wrist_wrench and wrist_goal")


def parallel_map(
    fn: Callable[[int], None], ids: Sequence[int] | np.ndarray | range, pool: ThreadPoolExecutor | None,
    num_threads: int,
) -> None:
    """``fn(i)`` for every ``i`` in ``ids`` on the calling thread and up to ``num_threads - 1`` threads of
    ``pool``, indices taken one at a time from a shared counter (MuJoCo releases the GIL inside its calls)."""
    ids = [int(i) for i in ids]
    counter = itertools.count()

    def work() -> None:
        while (k := next(counter)) < len(ids):  # next() on itertools.count is atomic under the GIL
            fn(ids[k])

    workers = min(num_threads, len(ids)) - 1
    futures = [pool.submit(work) for _ in range(workers)] if pool and workers > 0 else []
    work()
    for f in futures:
        f.result()


class BatchedSim:
    """N scenes stepped together at the control rate.

    ``step(finger_targets (N,2,22), wrist_wrench=(N,2,6) | wrist_goal=(pos (N,2,3), quat (N,2,4)))``
    applies the controls and advances each env by ``substeps`` physics steps: a wrench (held for the
    control step) for ``wrist_drive="wrench"`` scenes, or the goal pose of the impedance drive (the weld
    that MuJoCo evaluates at every physics step) for ``wrist_drive="impedance"`` scenes. The calling
    thread and ``num_threads - 1`` pool threads take envs one at a time from a shared counter (scenes of
    different tasks cost different times, so fixed chunks would leave a core idle); MuJoCo releases the
    GIL inside ``mj_step``. An optional ``after(i, data)`` runs right after env ``i``'s step in the same
    thread — the place for per-env reads, which then overlap with the other threads' physics.
    """

    def __init__(self, scenes: Sequence[Scene], *, num_threads: int | None = None):
        self.scenes = list(scenes)
        self.datas = [mujoco.MjData(s.model) for s in self.scenes]
        self.substeps = self.scenes[0].config.physics_substeps
        self.num_threads = num_threads or min(len(self.scenes), os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(self.num_threads - 1) if self.num_threads > 1 else None
        self._spare: OrderedDict[int, tuple] = OrderedDict()  # id(model) → (model, [MjData no slot uses now])

    def __len__(self) -> int:
        return len(self.scenes)

    def replace(self, i: int, scene: Scene) -> mujoco.MjData:
        """Put a (possibly different) scene into slot ``i`` with MjData in its initial state (``mj_resetData``,
        what a new MjData starts from): the slot's own when it already holds this scene, else one a slot gave
        back earlier for this scene's model, else a new one; returns the data."""
        if self.scenes[i] is scene:
            mujoco.mj_resetData(scene.model, self.datas[i])
            return self.datas[i]
        # the slot's old MjData is kept for the next env that gets its scene (allocating one costs ~0.6 ms);
        # at most one spare per slot is kept, the longest unused dropped (each reserves a ~18 MB arena)
        old = self.scenes[i].model
        self._spare.setdefault(id(old), (old, []))[1].append(self.datas[i])
        self._spare.move_to_end(id(old))
        spare = self._spare.get(id(scene.model), (None, []))[1]
        if spare:
            data = spare.pop()
            if not spare:
                del self._spare[id(scene.model)]
            mujoco.mj_resetData(scene.model, data)
        else:
            data = mujoco.MjData(scene.model)
        while sum(len(v) for _, v in self._spare.values()) > len(self.scenes):
            key, (_, datas) = next(iter(self._spare.items()))
            datas.pop(0)
            if not datas:
                del self._spare[key]
        self.scenes[i], self.datas[i] = scene, data
        return data

    def map(self, fn: Callable[[int], None], ids: Sequence[int] | np.ndarray | None = None) -> None:
        """Run ``fn(i)`` for every env index in ``ids`` (default: all) on the calling thread and the pool,
        envs taken one at a time from a shared counter. ``fn`` must touch only env ``i``'s data."""
        parallel_map(fn, range(len(self.scenes)) if ids is None else ids, self._pool, self.num_threads)

    def push(self, ids: Sequence[int] | np.ndarray | None = None) -> None:
        """After host-side writes to ``datas`` (resets, restores): nothing to do, the C physics steps them in
        place (a device backend uploads them here: :class:`dexfuture.sim.mjwarp.WarpBatchedSim`)."""

    def step(
        self,
        finger_targets: np.ndarray,
        wrist_wrench: np.ndarray | None = None,
        wrist_goal=None,
        after: Callable[[int, mujoco.MjData], None] | None = None,
    ) -> None:
        """Advance every env one control step (pass exactly one of ``wrist_wrench``, ``wrist_goal``)."""
        check_wrist_command(wrist_wrench, wrist_goal)

        def one(i: int) -> None:
            data = self.datas[i]
            control_step(
                self.scenes[i], data, finger_targets[i],
                wrist_wrench=None if wrist_wrench is None else wrist_wrench[i],
                wrist_goal=None if wrist_goal is None else (wrist_goal[0][i], wrist_goal[1][i]),
            )  # fmt: skip
            if after is not None:
                after(i, data)

        self.map(one)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
