"""Batched reads of N scenes' simulator state, with array ops instead of a Python loop per env.

Reading the state of one MjData the obvious way (``Scene.read_pose`` + ``read_velocities`` +
``tip_entity_distances``) costs ~40 small NumPy calls; for 16 envs at 60 Hz that Python overhead was
larger than the physics. Here each env contributes only a handful of raw array copies
(:meth:`StateBuffers.capture`, run by the physics worker threads right after that env's control step,
so they overlap with the other threads' ``mj_step``), and everything derived — link velocities, the
per-hand entity, fingertip→entity distances, joint power, the impedance drive's wrench — is computed
once for the whole batch. The results are bit-identical to the per-env :class:`~dexfuture.sim.scene.Scene`
readers (the same float operations, element by element; ``tests/sim/test_state.py`` checks it).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import mujoco
import numba
import numpy as np

from dexfuture.sim.physics import MAX_SPEED, take_divergence, weld_forces
from dexfuture.sim.scene import HAND_ENTITY_SLOT, Scene, tip_entity_distances
from dexfuture.targets import LiveState

TIP_DIST_CLIP = 0.2  # m: fingertip→entity distances are clipped here (observation scale)


@dataclass(frozen=True, eq=False)
class ReadTables:
    """Where one scene keeps what the batched reader needs (index arrays into its MjData arrays)."""

    nq: int
    nv: int
    nbody: int
    nu: int
    link_body: np.ndarray  # (2, 28) body ids
    link_root: np.ndarray  # (2, 28) root body of each link (for cvel → point velocity)
    joint_qpos: np.ndarray  # (2, 22)
    joint_dof: np.ndarray  # (2, 22)
    actuator: np.ndarray  # (2, 22)
    wrist_qpos: np.ndarray  # (2,) free-joint qpos address
    entity_body: np.ndarray  # (2,) body of each hand's entity (0 = world where the hand has none)
    entity_root: np.ndarray  # (2,)
    entity_valid: np.ndarray  # (2,) bool
    entity_mass: np.ndarray  # (2,) kg, 0 where the hand has no entity
    tip_body: np.ndarray  # (2, 5) fingertip bodies, TIP_ORDER
    tip_geoms: np.ndarray  # (G,) geoms of the hands' entities
    tip_geom_owner: np.ndarray  # (G,) hand whose entity the geom belongs to
    tip_geom_kind: np.ndarray  # (G,) SDF kind codes
    tip_geom_size: np.ndarray  # (G, 3)
    only_welds: bool  # the two wrist welds are the model's only equality constraints
    weld_ids: np.ndarray | None  # (2,) equality ids of the wrist welds (impedance drive), else None

    @staticmethod
    def of(scene: Scene) -> ReadTables:
        m = scene.model
        n_ent = scene.num_entities
        slots = np.array(HAND_ENTITY_SLOT)
        valid = slots < n_ent
        ent_body = np.where(valid, scene.entity_body_ids[np.minimum(slots, max(n_ent - 1, 0))] if n_ent else 0, 0)
        ent_mass = np.array([float(scene.entity_mass[s]) if v else 0.0 for s, v in zip(slots, valid)])
        geoms, owner = scene._tip_query
        weld = scene.wrist_weld_ids
        return ReadTables(
            nq=m.nq, nv=m.nv, nbody=m.nbody, nu=m.nu,
            link_body=scene.link_body_ids, link_root=m.body_rootid[scene.link_body_ids],
            joint_qpos=scene.joint_qpos_adr, joint_dof=scene.joint_dof_adr, actuator=scene.actuator_ids,
            wrist_qpos=scene.wrist_qpos_adr, entity_body=ent_body.astype(np.intp),
            entity_root=m.body_rootid[ent_body], entity_valid=valid, entity_mass=ent_mass,
            tip_body=scene._tip_body_ids.reshape(2, 5), tip_geoms=geoms, tip_geom_owner=owner,
            tip_geom_kind=scene._tip_geom_kind, tip_geom_size=m.geom_size[geoms],
            only_welds=m.neq == 2,
            weld_ids=None if weld is None else np.asarray(weld),
        )  # fmt: skip


def read_tables(scene: Scene) -> ReadTables:
    """The scene's :class:`ReadTables`, built once and kept on the scene."""
    tables = scene.__dict__.get("_read_tables")
    if tables is None:
        tables = scene.__dict__["_read_tables"] = ReadTables.of(scene)
    return tables


# ReadTables fields stacked over the batch as they are, and the per-geom ones padded to the most geoms (fill)
_STACKED = ("link_body", "link_root", "joint_qpos", "joint_dof", "actuator", "wrist_qpos", "entity_body",
            "entity_root", "entity_valid", "entity_mass", "tip_body")  # fmt: skip
_PADDED = {"tip_geom_owner": -1, "tip_geom_kind": -1, "tip_geom_size": 1.0}


_LIVE_FIELDS = ("wrist_pos", "wrist_quat", "wrist_lin_vel", "wrist_ang_vel", "link_pos", "link_vel", "entity_pos",
                "entity_quat", "entity_lin_vel", "entity_ang_vel")  # the order _live_state returns them in


@numba.njit(cache=True)
def _live_state(xpos, xquat, cvel, subtree_com, link_body, link_root, entity_body, entity_root, entity_valid):
    """The :class:`LiveState` fields (:data:`_LIVE_FIELDS` order) from the captured MjData arrays: a point's
    velocity is ``v + ω × (p − subtree_com[root])`` from ``cvel = [ω, v]``; quaternions wxyz → xyzw; an
    invalid entity slot gives zeros and the identity."""
    n, _, n_links = link_body.shape
    link_pos = np.empty((n, 2, n_links, 3))
    link_vel = np.empty((n, 2, n_links, 3))
    link_omega = np.empty((n, 2, 3))
    wrist_quat = np.empty((n, 2, 4))
    ent_pos = np.zeros((n, 2, 3))
    ent_quat = np.zeros((n, 2, 4))
    ent_lin = np.zeros((n, 2, 3))
    ent_ang = np.zeros((n, 2, 3))
    for e in range(n):
        for h in range(2):
            for k in range(n_links):
                b, r = link_body[e, h, k], link_root[e, h, k]
                p = xpos[e, b]
                c = cvel[e, b]
                dx, dy, dz = p[0] - subtree_com[e, r, 0], p[1] - subtree_com[e, r, 1], p[2] - subtree_com[e, r, 2]
                link_pos[e, h, k] = p
                link_vel[e, h, k, 0] = c[3] + (c[1] * dz - c[2] * dy)
                link_vel[e, h, k, 1] = c[4] + (c[2] * dx - c[0] * dz)
                link_vel[e, h, k, 2] = c[5] + (c[0] * dy - c[1] * dx)
                if k == 0:
                    link_omega[e, h] = c[:3]
                    q = xquat[e, b]
                    wrist_quat[e, h, :3] = q[1:]
                    wrist_quat[e, h, 3] = q[0]
            if not entity_valid[e, h]:
                ent_quat[e, h, 3] = 1.0
                continue
            b, r = entity_body[e, h], entity_root[e, h]
            p = xpos[e, b]
            c = cvel[e, b]
            dx, dy, dz = p[0] - subtree_com[e, r, 0], p[1] - subtree_com[e, r, 1], p[2] - subtree_com[e, r, 2]
            ent_pos[e, h] = p
            q = xquat[e, b]
            ent_quat[e, h, :3] = q[1:]
            ent_quat[e, h, 3] = q[0]
            ent_lin[e, h, 0] = c[3] + (c[1] * dz - c[2] * dy)
            ent_lin[e, h, 1] = c[4] + (c[2] * dx - c[0] * dz)
            ent_lin[e, h, 2] = c[5] + (c[0] * dy - c[1] * dx)
            ent_ang[e, h] = c[:3]
    wrist_pos = link_pos[:, :, 0].copy()
    wrist_lin = link_vel[:, :, 0].copy()
    return wrist_pos, wrist_quat, wrist_lin, link_omega, link_pos, link_vel, ent_pos, ent_quat, ent_lin, ent_ang


class StateBuffers:
    """Raw state of N MjData objects, padded to the largest scene, and the batch's derived quantities.

    Call :meth:`set_scene` when env ``i`` gets a (new) scene, :meth:`capture` after each physics update
    of env ``i`` (any thread), then read the batched properties. Shapes use ``N`` envs, hand axis 2.
    """

    def __init__(self, scenes: list[Scene]):
        self.num_envs = len(scenes)
        self._tables: list[ReadTables | None] = [None] * self.num_envs
        self._dims = (0, 0, 0, 0, 0)  # nq, nv, nbody, nu, n tip geoms
        for i, s in enumerate(scenes):
            self.set_scene(i, s)

    # ---- layout -------------------------------------------------------------------------------
    def _alloc(self, nq: int, nv: int, nbody: int, nu: int, ng: int) -> None:
        n = self.num_envs
        old = self.__dict__.copy()
        self.qpos = np.zeros((n, nq))
        self.qvel = np.zeros((n, nv))
        self.xpos = np.zeros((n, nbody, 3))
        self.xquat = np.zeros((n, nbody, 4))
        self.cvel = np.zeros((n, nbody, 6))
        self.subtree_com = np.zeros((n, nbody, 3))
        self.actuator_force = np.zeros((n, nu))
        self.weld_force = np.zeros((n, 2, 6))
        self.auto_reset = np.zeros(n, bool)
        self.geom_xpos = np.zeros((n, max(ng, 1), 3))
        self.geom_xmat = np.zeros((n, max(ng, 1), 3, 3))
        self.geom_xmat[:] = np.eye(3)
        if "qpos" in old:  # keep what was captured so far
            for name in ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com", "actuator_force", "geom_xpos",
                         "geom_xmat"):  # fmt: skip
                src = old[name]
                getattr(self, name)[(slice(None), *(slice(0, d) for d in src.shape[1:]))] = src
            self.weld_force[:] = old["weld_force"]
            self.auto_reset[:] = old["auto_reset"]
        self._dims = (nq, nv, nbody, nu, ng)

    def set_scene(self, i: int, scene: Scene) -> None:
        t = read_tables(scene)
        dims = (t.nq, t.nv, t.nbody, t.nu, len(t.tip_geoms))
        grown = any(d > have for d, have in zip(dims, self._dims))
        if grown:
            self._alloc(*(max(d, have) for d, have in zip(dims, self._dims)))
        self._tables[i] = t
        if grown or "_index" not in self.__dict__:
            self.__dict__.pop("_index", None)  # the stacked index tables are rebuilt on next use
        else:  # same padding: only this env's rows change
            ix = self._index
            for name in _STACKED:
                ix[name][i] = getattr(t, name)
            for name, fill in _PADDED.items():
                v = getattr(t, name)
                ix[name][i] = fill
                ix[name][i, : len(v)] = v
        # a smaller scene leaves stale padding behind: zero this env's rows
        for arr in (self.qpos, self.qvel, self.actuator_force, self.xpos, self.cvel, self.subtree_com, self.geom_xpos):
            arr[i] = 0.0
        self.xquat[i] = 0.0
        self.geom_xmat[i] = np.eye(3)

    @cached_property
    def _index(self) -> dict[str, np.ndarray]:
        """Per-env index tables stacked over the batch (invalidated by :meth:`set_scene`)."""
        tabs = self._tables
        ng = max(1, self._dims[4])

        def pad(name: str, fill=0):
            out = np.full((self.num_envs, ng, *getattr(tabs[0], name).shape[1:]), fill, getattr(tabs[0], name).dtype)
            for i, t in enumerate(tabs):
                v = getattr(t, name)
                out[i, : len(v)] = v
            return out

        stack = {name: np.stack([getattr(t, name) for t in tabs]) for name in _STACKED}
        stack.update({name: pad(name, fill) for name, fill in _PADDED.items()})
        return stack

    # ---- capture (one env, any thread) -----------------------------------------------------------
    def capture(self, i: int, data: mujoco.MjData) -> None:
        """Copy env ``i``'s raw state (after its kinematics are current)."""
        t = self._tables[i]
        self.qpos[i, : t.nq] = data.qpos
        self.qvel[i, : t.nv] = data.qvel
        self.xpos[i, : t.nbody] = data.xpos
        self.xquat[i, : t.nbody] = data.xquat
        self.cvel[i, : t.nbody] = data.cvel
        self.subtree_com[i, : t.nbody] = data.subtree_com
        self.actuator_force[i, : t.nu] = data.actuator_force
        g = len(t.tip_geoms)
        if g:
            self.geom_xpos[i, :g] = data.geom_xpos[t.tip_geoms]
            self.geom_xmat[i, :g] = data.geom_xmat[t.tip_geoms].reshape(g, 3, 3)
        if t.weld_ids is not None:
            self.weld_force[i] = weld_forces(data, t.weld_ids, only_welds=t.only_welds)
        self.auto_reset[i] = take_divergence(data)  # MuJoCo reset a diverged simulation to qpos0 (and only warned)

    # ---- batched reads ---------------------------------------------------------------------------
    def _gather(self, arr: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """``arr (N, K, ...)`` at per-env indices ``idx (N, ...)`` → ``(N, ..., *arr.shape[2:])``."""
        rows = np.arange(self.num_envs).reshape((-1,) + (1,) * (idx.ndim - 1))
        return arr[rows, idx]

    def unstable(self, max_speed: float = MAX_SPEED) -> np.ndarray:
        """``(N,)`` bool: the state is not finite or absurdly fast (:func:`dexfuture.sim.physics.is_unstable`;
        padding is zero, so it is neutral), or MuJoCo found it diverged and reset it to ``qpos0`` during the
        last captured step (its bad-qpos/qvel/qacc warnings)."""
        finite = np.isfinite(self.qpos).all(-1) & np.isfinite(self.qvel).all(-1)
        with np.errstate(invalid="ignore"):
            fast = np.abs(self.qvel).max(-1) > max_speed
        return ~finite | fast | self.auto_reset

    def live_state(self) -> LiveState:
        """:class:`LiveState` of every env (batch ``(N,)``), equal to ``Scene.read_pose`` + ``read_velocities``
        gathered per hand (bit for bit: the same float operations, in one compiled pass)."""
        ix = self._index
        fields = _live_state(
            self.xpos, self.xquat, self.cvel, self.subtree_com, ix["link_body"], ix["link_root"],
            ix["entity_body"], ix["entity_root"], ix["entity_valid"],
        )  # fmt: skip
        return LiveState.trusted(**dict(zip(_LIVE_FIELDS, fields)))

    def joint_pos(self) -> np.ndarray:
        """``(N, 2, 22)`` rad."""
        return self._gather(self.qpos, self._index["joint_qpos"])

    def joint_vel(self) -> np.ndarray:
        """``(N, 2, 22)`` rad/s."""
        return self._gather(self.qvel, self._index["joint_dof"])

    def wrist_qpos(self) -> np.ndarray:
        """``(N, 2, 7)`` free-joint coordinates of the palms: position, quaternion wxyz."""
        adr = self._index["wrist_qpos"][..., None] + np.arange(7)
        return self._gather(self.qpos, adr)

    def entity_mass(self) -> np.ndarray:
        """``(N, 2)`` kg of each hand's entity (0 where it has none)."""
        return self._index["entity_mass"]

    def finger_power(self) -> np.ndarray:
        """``(N, 2)`` W: ``Σ |τ · q̇|`` over each hand's finger joints."""
        ix = self._index
        tau = self._gather(self.actuator_force, ix["actuator"])
        return np.abs(tau * self._gather(self.qvel, ix["joint_dof"])).sum(-1)

    def drive_wrench(self) -> np.ndarray:
        """``(N, 2, 6)`` the impedance wrist drive's constraint forces (as :func:`physics.drive_wrench`)."""
        return self.weld_force

    def tip_entity_distances(self, max_dist: float = TIP_DIST_CLIP) -> np.ndarray:
        """``(N, 2, 5)`` m from each fingertip to its hand's entity surface, clipped to ``[0, max_dist]``
        (:func:`dexfuture.sim.scene.tip_entity_distances`, as :meth:`Scene.tip_entity_distances`)."""
        ix = self._index
        return tip_entity_distances(
            self._gather(self.xpos, ix["tip_body"]), self.geom_xpos, self.geom_xmat, ix["tip_geom_kind"],
            ix["tip_geom_size"], ix["tip_geom_owner"], max_dist,
        )  # fmt: skip
