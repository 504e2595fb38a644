"""The MuJoCo Warp physics backend: the env's scenes as the worlds of batched models on a Warp device.

:class:`WarpBatchedSim` has :class:`dexfuture.sim.physics.BatchedSim`'s interface, so the env
(:class:`dexfuture.sim.env.tracking.TrackingEnv`, ``EnvConfig(backend="mjwarp")``) runs on it unchanged:

- **One batched model per structure.** Scenes whose compiled models agree in every field but the
  per-world ones (:data:`PER_WORLD_FIELDS`: geom sizes, placements, friction and bounding volumes; body
  masses, centres of mass, inertias and the derived inverse weights) share one ``mujoco_warp.Model``; those
  fields carry a leading world axis, filled from each world's own compiled model. An env gets one structure
  per task from :mod:`dexfuture.sim.structure` (pad geoms where a task draws a count of parts). Env slot
  ``i`` is world ``i`` of its structure's model; a structure's model is stepped when any slot holds it (the
  other worlds of it idle along).
- **Stepping on the device.** A control step uploads the controls (finger targets, wrist goals or wrenches:
  ``(N, ·)`` arrays), runs ``physics_substeps`` ``mujoco_warp.step`` calls and the kinematics sync
  (:func:`dexfuture.sim.physics.sync_kinematics`' three stages) on the device.
- **Host mirrors.** ``datas[i]`` is a ``mujoco.MjData`` of world ``i``'s own model that mirrors the state
  the env reads: after every step ``qpos``, ``qvel``, ``act``, ``qacc_warmstart``, ``time``, ``xpos``,
  ``xquat``, ``xmat``, ``cvel``, ``subtree_com``, ``geom_xpos``, ``geom_xmat``, ``actuator_force`` and the
  wrist welds' constraint forces (``efc_force`` rows 0–11, the rows :func:`dexfuture.sim.physics.weld_forces`
  reads) come back in one batched copy per field. Contacts stay on the device (the mirror's are those of
  its last host-side computation). Resets, settling and restores run in MuJoCo C on the mirror, then
  :meth:`push` uploads that world's state.

So the physics runs batched on the device; the observations, rewards and resets of the env are still
computed on the host from the mirrors (a copy per step). Warp is float32, MuJoCo C float64: trajectories
agree to a stated tolerance, not bit for bit (tests/sim/test_mjwarp.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

from dexfuture.sim.physics import apply_controls, check_wrist_command, parallel_map
from dexfuture.sim.scene import Scene

# Model fields that differ between the episodes of one structure, batched per world (mujoco_warp.Model spec "*")
PER_WORLD_FIELDS = (
    "body_ipos", "body_iquat", "body_mass", "body_subtreemass", "body_inertia", "body_invweight0",
    "dof_invweight0", "geom_size", "geom_aabb", "geom_rbound", "geom_pos", "geom_quat", "geom_friction",
    "geom_rgba", "cam_poscom0", "light_poscom0",
)  # fmt: skip
# Model fields that may differ within a structure and that the batched model takes from its first world:
# dof_length only weights velocities for sleeping (off in these scenes)
SHARED_FROM_FIRST = ("dof_length",)

# state fields uploaded by push() (host mirror → device), per world
_PUSHED = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "xfrc_applied", "qfrc_applied", "qacc_warmstart")
# state fields read back after every step (device → host mirrors)
_PULLED = ("qpos", "qvel", "act", "qacc_warmstart", "xpos", "xquat", "xmat", "cvel", "subtree_com", "geom_xpos",
           "geom_xmat", "actuator_force")  # fmt: skip
_CONTROLS = ("ctrl", "xfrc_applied", "mocap_pos", "mocap_quat")  # per step host → device
_NO_WRENCH = np.zeros((2, 6))
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
_WELD_ROWS = 6


def model_has(model: mujoco.MjModel, control: str) -> bool:
    """Whether ``model`` has any element of the control field ``control`` (mocap fields need mocap bodies)."""
    return bool(model.nmocap) if control.startswith("mocap") else True


def import_warp():
    """``(warp, mujoco_warp)``; a one-line ImportError saying how to install them when absent."""
    try:
        import mujoco_warp
        import warp
    except ImportError as e:
        raise ImportError(
            f"the mjwarp backend needs the optional packages mujoco-warp and warp-lang ({e}): "
            "pip install 'dexfuture[warp]'"
        ) from None
    warp.config.quiet = True  # no start-up banner
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)  # no line per kernel module loaded
    return warp, mujoco_warp


def default_device(warp) -> str:
    """``"cuda"`` where Warp sees a GPU, else ``"cpu"``."""
    warp.init()
    return "cuda" if warp.is_cuda_available() else "cpu"


def structure_key(model: mujoco.MjModel) -> str:
    """A digest of every ``mujoco_warp.Model`` field of ``model`` except the per-world ones: two models with the
    same key can be worlds of one batched model."""
    _, mjw = import_warp()
    names = sorted(f.name for f in dataclasses.fields(mjw.Model))
    h = hashlib.sha1()
    for name in names:
        if name in PER_WORLD_FIELDS or name in SHARED_FROM_FIRST or not hasattr(model, name):
            continue
        v = getattr(model, name)
        if isinstance(v, np.ndarray) and v.dtype != object:
            h.update(name.encode())
            h.update(np.ascontiguousarray(v).tobytes())
    for name in ("timestep", "impratio", "noslip_iterations", "integrator", "cone", "gravity"):
        h.update(np.asarray(getattr(model.opt, name)).tobytes())
    return h.hexdigest()


class _Structure:
    """One batched model (``nworld`` = the env's slots) and its device data."""

    def __init__(self, model: mujoco.MjModel, nworld: int, device: str, nconmax: int, njmax: int):
        wp, mjw = import_warp()
        self.wp, self.mjw, self.device = wp, mjw, device
        self.template = model
        with wp.ScopedDevice(device):
            self.m = mjw.put_model(model, batch_sizes={f: nworld for f in PER_WORLD_FIELDS})
            data = mujoco.MjData(model)
            mujoco.mj_forward(model, data)
            self.d = mjw.put_data(model, data, nworld=nworld, nconmax=nconmax, njmax=njmax)
        self.fields = {f: getattr(self.m, f).numpy() for f in PER_WORLD_FIELDS}  # host copies, (nworld, ...)
        self._dirty_fields = False
        self.active = np.zeros(nworld, bool)
        # host staging of the controls, uploaded whole each step (rows of idle worlds keep their last values)
        self.controls = {name: getattr(self.d, name).numpy() for name in _CONTROLS if model_has(model, name)}

    def set_world_model(self, w: int, model: mujoco.MjModel) -> None:
        for f, host in self.fields.items():
            host[w] = np.asarray(getattr(model, f)).reshape(host.shape[1:])
        self._dirty_fields = True

    def upload_fields(self) -> None:
        if self._dirty_fields:
            for f, host in self.fields.items():
                getattr(self.m, f).assign(host)
            self._dirty_fields = False

    def push(self, worlds: Sequence[int], datas: Sequence[mujoco.MjData]) -> None:
        """The state of ``worlds`` from host MjData of their models (one download and upload per field)."""
        for name in (*_PUSHED, "time"):
            dst = getattr(self.d, name)
            arr = self.controls[name] if name in self.controls else dst.numpy()
            for w, data in zip(worlds, datas):
                arr[w] = np.asarray(getattr(data, name)).reshape(arr.shape[1:])
            dst.assign(arr)

    def step(self, substeps: int) -> None:
        """Upload the staged controls, run ``substeps`` physics steps and the kinematics sync on the device."""
        wp, mjw = self.wp, self.mjw
        self.upload_fields()
        with wp.ScopedDevice(self.device):
            for name, host in self.controls.items():
                getattr(self.d, name).assign(host)
            for _ in range(substeps):
                mjw.step(self.m, self.d)
            mjw.kinematics(self.m, self.d)  # as sync_kinematics: poses and velocities of the new state
            mjw.com_pos(self.m, self.d)
            mjw.com_vel(self.m, self.d)

    def pull(self) -> dict[str, np.ndarray]:
        out = {name: getattr(self.d, name).numpy() for name in _PULLED}
        out["time"] = self.d.time.numpy()
        efc = self.d.efc
        out["efc_type"], out["efc_id"], out["efc_force"] = efc.type.numpy(), efc.id.numpy(), efc.force.numpy()
        out["nefc"] = self.d.nefc.numpy()
        nacon, naconmax = int(self.d.nacon.numpy()[0]), int(self.d.naconmax)
        if nacon > naconmax:
            raise RuntimeError(f"mjwarp backend: {nacon} contacts over the {naconmax} allocated; raise nconmax")
        return out


class WarpBatchedSim:
    """``WarpBatchedSim(scenes, device=, nconmax=, njmax=, num_threads=)``:
    :class:`~dexfuture.sim.physics.BatchedSim`'s interface (``scenes``, ``datas``, ``step``, ``replace``, ``map``,
    ``push``, ``close``) on MuJoCo Warp; see the module docstring. ``nconmax`` contacts and ``njmax``
    constraint rows are allocated per world; ``num_threads`` run the host-side work of :meth:`map` (resets)."""

    def __init__(
        self, scenes: Sequence[Scene], *, device: str = "", nconmax: int = 160, njmax: int = 768,
        num_threads: int | None = None,
    ):  # fmt: skip
        wp, _ = import_warp()
        self.device = device or default_device(wp)
        self.nconmax, self.njmax = nconmax, njmax
        self.scenes = list(scenes)
        self.substeps = self.scenes[0].config.physics_substeps
        self.num_threads = num_threads or min(len(self.scenes), os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(self.num_threads - 1) if self.num_threads > 1 else None
        self._structures: dict[str, _Structure] = {}
        self._key_of_model: dict[int, str] = {}
        self._models: dict[int, mujoco.MjModel] = {}  # keep the models whose ids key the caches alive
        self._world_key: list[str] = [""] * len(self.scenes)
        self.datas = [mujoco.MjData(s.model) for s in self.scenes]
        for i, s in enumerate(self.scenes):
            self._assign(i, s)

    def __len__(self) -> int:
        return len(self.scenes)

    def _key(self, model: mujoco.MjModel) -> str:
        if id(model) not in self._key_of_model:
            self._key_of_model[id(model)] = structure_key(model)
            self._models[id(model)] = model
        return self._key_of_model[id(model)]

    def _assign(self, i: int, scene: Scene) -> None:
        key = self._key(scene.model)
        old = self._world_key[i]
        if old and old != key:
            self._structures[old].active[i] = False
        if key not in self._structures:
            self._structures[key] = _Structure(scene.model, len(self.scenes), self.device, self.nconmax, self.njmax)
        st = self._structures[key]
        st.set_world_model(i, scene.model)
        st.active[i] = True
        self._world_key[i] = key

    @property
    def num_structures(self) -> int:
        """Batched models built so far (one per structure the slots have held)."""
        return len(self._structures)

    def replace(self, i: int, scene: Scene) -> mujoco.MjData:
        """Slot ``i`` holds ``scene`` with a fresh host MjData (``mj_resetData`` state); call :meth:`push` after
        writing a state into it."""
        if self.scenes[i] is scene:
            mujoco.mj_resetData(scene.model, self.datas[i])
        else:
            self.scenes[i], self.datas[i] = scene, mujoco.MjData(scene.model)
            self._assign(i, scene)
        return self.datas[i]

    def push(self, ids: Sequence[int] | np.ndarray | None = None) -> None:
        """Upload the host mirrors of slots ``ids`` (default: all) after host-side writes (reset, restore)."""
        ids = range(len(self.scenes)) if ids is None else [int(i) for i in ids]
        by_structure: dict[str, list[int]] = {}
        for i in ids:
            by_structure.setdefault(self._world_key[i], []).append(i)
        for key, worlds in by_structure.items():
            self._structures[key].push(worlds, [self.datas[w] for w in worlds])

    def map(self, fn: Callable[[int], None], ids: Sequence[int] | np.ndarray | None = None) -> None:
        """Run ``fn(i)`` for every slot in ``ids`` (default: all) on the host threads: MuJoCo C work on the
        mirrors (resets, settling); :meth:`push` uploads them afterwards. ``fn`` must touch only slot ``i``."""
        parallel_map(fn, range(len(self.scenes)) if ids is None else ids, self._pool, self.num_threads)

    def step(
        self,
        finger_targets: np.ndarray,
        wrist_wrench: np.ndarray | None = None,
        wrist_goal=None,
        after: Callable[[int, mujoco.MjData], None] | None = None,
    ) -> None:
        """Advance every env one control step on the device (exactly one of ``wrist_wrench``, ``wrist_goal``),
        then refresh the host mirrors and call ``after(i, data)`` per env."""
        check_wrist_command(wrist_wrench, wrist_goal)
        for i, (scene, data) in enumerate(zip(self.scenes, self.datas)):  # controls written as the C step does
            if wrist_goal is not None:
                scene.set_wrist_goal(data, wrist_goal[0][i], wrist_goal[1][i])
            wrench = _NO_WRENCH if wrist_wrench is None else wrist_wrench[i]
            apply_controls(scene, data, finger_targets[i], wrench)
        for st in self._structures.values():
            worlds = np.flatnonzero(st.active)
            if len(worlds) == 0:
                continue
            for name, host in st.controls.items():
                for w in worlds:
                    host[w] = getattr(self.datas[w], name)
            st.step(self.substeps)
            state = st.pull()
            for w in worlds:
                self._mirror(int(w), state)
                if after is not None:
                    after(int(w), self.datas[w])

    def _mirror(self, w: int, state: dict[str, np.ndarray]) -> None:
        d = self.datas[w]
        for name in _PULLED:
            dst = getattr(d, name)
            if dst.size:
                dst[:] = state[name][w].reshape(dst.shape)
        d.time = float(state["time"][w])
        # the wrist welds' rows, where the host's own computation put them (rows 0-11, weld order)
        n = min(int(state["nefc"][w]), state["efc_type"].shape[1])
        kind, ids, force = state["efc_type"][w, :n], state["efc_id"][w, :n], state["efc_force"][w, :n]
        if d.nefc >= 2 * _WELD_ROWS:
            for e in range(min(2, self.scenes[w].model.neq)):
                rows = np.flatnonzero((kind == _EQUALITY) & (ids == e))
                if len(rows) == _WELD_ROWS:
                    d.efc_force[e * _WELD_ROWS : (e + 1) * _WELD_ROWS] = force[rows]

    def contacts(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(geom1, geom2, dist)`` of env ``i``'s contacts after its last step, read from the device (the
        constraint contacts, as MuJoCo C lists them in ``data.contact``)."""
        d = self._structures[self._world_key[i]].d
        n = min(int(d.nacon.numpy()[0]), int(d.naconmax))
        mine = d.contact.worldid.numpy()[:n] == i
        geom = d.contact.geom.numpy()[:n][mine]
        return geom[:, 0], geom[:, 1], d.contact.dist.numpy()[:n][mine]

    def close(self) -> None:
        self._structures.clear()
        if self._pool is not None:
            self._pool.shutdown()
