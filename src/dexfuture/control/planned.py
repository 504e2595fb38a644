"""Planning baselines (DexWM-style): CEM over action sequences, scored in the policy's target space.

The planner acts in its own action space (:func:`planner_env_config`): per hand a wrist goal relative to the
current wrist pose and absolute finger position targets, no smoothing, so the next state depends on the
present state and the action only. At every control step it plans ``horizon`` actions with the
cross-entropy method (sample around a Gaussian, keep the ``elites`` cheapest, refit, ``iterations`` times),
executes the first action and replans; the next plan starts from the last one shifted by a step.

A candidate sequence is scored by rolling a model forward and measuring the predicted state at
``goal_horizon`` steps against the demo's reference at that horizon (the paper's "GT target" goal: the next
frame for goal horizon 1, the frame 16 ahead for 16) with :func:`target_space_cost`. Two models:

- :class:`WorldModelPlanner`: the learned action-conditioned :class:`~dexfuture.models.world_model.WorldModel`
  (the paper's DexWM baseline, state-based);
- :class:`SimulatorPlanner`: MuJoCo itself, from copies of each env's exact state — a perfect model, the
  upper bound of what this planner can reach, and its cost.

Only the steps up to the goal horizon change the cost, so the rollouts stop there (``rollout_to_goal``): a
goal-1 plan rolls out one step. The paper's budget is :meth:`CEMConfig.paper`; DexWM's original image-goal
budget :meth:`CEMConfig.dexwm_original`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import mujoco
import numpy as np
import torch

from dexfuture.geometry.rotations import wxyz_to_xyzw
from dexfuture.geometry.rotations_torch import quat_mul, quat_to_axis_angle
from dexfuture.models.precision import resolve_precision
from dexfuture.models.world_model import STATE_FIELDS, WorldModel, flatten_state, unflatten_state
from dexfuture.sim.env import EnvConfig
from dexfuture.sim.env.actions import command_to_action, decode_planner_action
from dexfuture.sim.physics import sync_kinematics
from dexfuture.sim.scene import Scene
from dexfuture.spec.hands import Hand
from dexfuture.spec.layout import ACTION, ACTION_DIM, HAND_ACTION_DIM

_JOINTS = ACTION.index("joints")


def planner_env_config(base: EnvConfig) -> EnvConfig:
    """``base`` with the planner's action space: wrist goal relative to the current pose, absolute finger
    targets, no smoothing (the state + action are then all the next state depends on)."""
    return replace(base, action_base="current", joint_action="absolute", wrist_action="pose", ema=1.0)


@dataclass(frozen=True)
class CEMConfig:
    horizon: int = 16  # actions planned per step
    samples: int = 128  # candidate sequences per iteration
    elites: int = 16
    iterations: int = 4
    goal_horizon: int = 16  # steps ahead of the demo reference the plan is scored at (1 or 16 in the paper)
    init_std: float = 0.3  # action units ([-1, 1] per dim)
    min_std: float = 0.02
    rollout_to_goal: bool = True  # roll out only to the goal horizon (later steps cannot change the cost)

    def __post_init__(self) -> None:
        if min(self.horizon, self.samples, self.elites, self.iterations, self.goal_horizon) < 1:
            raise ValueError("CEMConfig: horizon, samples, elites, iterations and goal_horizon must be ≥ 1")
        if self.elites > self.samples:
            raise ValueError(f"CEMConfig: elites ({self.elites}) > samples ({self.samples})")
        if self.goal_horizon > self.horizon:
            raise ValueError(f"CEMConfig: goal_horizon {self.goal_horizon} > horizon {self.horizon}")

    @classmethod
    def paper(cls, goal_horizon: int = 16) -> CEMConfig:
        """The paper's state-based budget: horizon 16, 128 samples, 16 elites, 4 iterations."""
        return cls(horizon=16, samples=128, elites=16, iterations=4, goal_horizon=goal_horizon)

    @classmethod
    def dexwm_original(cls, goal_horizon: int = 3) -> CEMConfig:
        """DexWM's original image-goal budget: horizon 3, 1024 samples, 10 elites, 10 iterations."""
        return cls(horizon=3, samples=1024, elites=10, iterations=10, goal_horizon=goal_horizon)

    @property
    def rollout_steps(self) -> int:
        return self.goal_horizon if self.rollout_to_goal else self.horizon


def cem_minimize(
    cost: Callable[[np.ndarray], np.ndarray],
    mean: np.ndarray,
    config: CEMConfig,
    rng: np.random.Generator,
    *,
    std: np.ndarray | float | None = None,
    low: float = -1.0,
    high: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimise ``cost(samples (N, S, T, A)) → (N, S)`` over sequences ``(T, A)`` for N problems at once.

    ``mean (N, T, A)`` is the start; every sample is clipped to [``low``, ``high``] (the action limits) before
    it is scored. → (the elites' mean after the last iteration ``(N, T, A)``, the lowest cost seen ``(N,)``)."""
    mean = np.clip(np.asarray(mean, np.float64), low, high)
    std = np.full_like(mean, config.init_std) if std is None else np.broadcast_to(std, mean.shape).astype(np.float64)
    n = mean.shape[0]
    best_cost = np.full(n, np.inf)
    for _ in range(config.iterations):
        noise = rng.standard_normal((n, config.samples, *mean.shape[1:]))
        samples = np.clip(mean[:, None] + std[:, None] * noise, low, high)
        samples[:, 0] = mean  # the current mean is always a candidate
        costs = np.asarray(cost(samples), np.float64)
        if costs.shape != (n, config.samples):
            raise ValueError(f"cem_minimize: cost returned {costs.shape}, expected {(n, config.samples)}")
        elite_idx = np.argsort(costs, axis=1)[:, : config.elites]
        elites = np.take_along_axis(samples, elite_idx[:, :, None, None], axis=1)
        best_cost = np.minimum(best_cost, np.take_along_axis(costs, elite_idx[:, :1], axis=1)[:, 0])
        mean = elites.mean(1)
        std = np.maximum(elites.std(1), config.min_std)
    return mean, best_cost


@dataclass(frozen=True)
class CostWeights:
    """Weights of :func:`target_space_cost` (m per m, m per rad): per hand, wrist position and orientation,
    the mean fingertip and the mean link error, the hand's entity position and orientation."""

    wrist_pos: float = 1.0
    wrist_rot: float = 0.05
    tips: float = 2.0
    links: float = 1.0
    entity_pos: float = 2.0
    entity_rot: float = 0.05


def target_space_cost(
    predicted: Mapping[str, torch.Tensor], goal: Mapping[str, torch.Tensor], tip_links: torch.Tensor,
    weights: CostWeights = CostWeights(),
) -> torch.Tensor:
    """Distance of predicted states to the goal in the terms the tracker is judged on.

    ``predicted[f]`` ``(..., *shape)`` and ``goal[f]`` broadcastable, for f in wrist_pos, wrist_quat, link_pos,
    entity_pos, entity_quat (hand axis first, as :class:`~dexfuture.targets.LiveState`); ``tip_links (2, 5)``
    the fingertip link indices per hand → ``(...)`` cost in metres-equivalent (summed over both hands)."""

    def angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        conj = torch.cat([-b[..., :3], b[..., 3:]], dim=-1)
        return quat_to_axis_angle(quat_mul(a, conj)).norm(dim=-1)

    link_err = (predicted["link_pos"] - goal["link_pos"]).norm(dim=-1)  # (..., 2, 28)
    tips = torch.stack([link_err[..., h, tip_links[h]] for h in range(2)], dim=-2).mean(-1)
    per_hand = (weights.wrist_pos * (predicted["wrist_pos"] - goal["wrist_pos"]).norm(dim=-1)
                + weights.wrist_rot * angle(predicted["wrist_quat"], goal["wrist_quat"])
                + weights.tips * tips + weights.links * link_err[..., 1:].mean(-1)
                + weights.entity_pos * (predicted["entity_pos"] - goal["entity_pos"]).norm(dim=-1)
                + weights.entity_rot * angle(predicted["entity_quat"], goal["entity_quat"]))  # fmt: skip
    return per_hand.sum(-1)


_GOAL_FIELDS = ("wrist_pos", "wrist_quat", "link_pos", "entity_pos", "entity_quat")


def goal_tensors(goal) -> dict[str, torch.Tensor]:
    """The cost's fields of a :class:`~dexfuture.targets.Reference` / LiveState with batch ``(N,)``."""
    return {f: torch.as_tensor(np.asarray(getattr(goal, f)), dtype=torch.float32) for f in _GOAL_FIELDS}


def world_state(live, joint_pos: np.ndarray, joint_vel: np.ndarray) -> np.ndarray:
    """A :class:`LiveState` (batch ``(N,)``) and the joints ``(N, 2, 22)`` → the world model's ``(N, 476)``."""
    fields = {f: getattr(live, f) for f in STATE_FIELDS if f not in ("joint_pos", "joint_vel")}
    return flatten_state({**fields, "joint_pos": joint_pos, "joint_vel": joint_vel})


def hold_action(joint_targets: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``(N, 56)``: keep the wrists where they are and the fingers' present position targets ``(N, 2, 22)``."""
    a = np.zeros((*joint_targets.shape[:-2], 2, HAND_ACTION_DIM))
    a[..., _JOINTS] = 2 * (np.clip(joint_targets, lo, hi) - lo) / (hi - lo) - 1
    return a.reshape(*a.shape[:-2], ACTION_DIM)


def floor_action(reference, wrist_pos: np.ndarray, wrist_quat: np.ndarray, *, config: EnvConfig,
                 hands: Sequence[Hand]) -> np.ndarray:  # fmt: skip
    """The PD floor's command (go to the reference's wrist pose and its joint angles squeezed into the grasp) as
    the planner-space action ``(N, 56)`` from wrists at ``wrist_pos (N, 2, 3)``, ``wrist_quat (N, 2, 4)``."""
    lo, hi = np.stack([h.dof_lower for h in hands]), np.stack([h.dof_upper for h in hands])
    squeeze = config.grasp_squeeze * np.stack([h.flexion_mask for h in hands])
    return command_to_action(np.asarray(reference.joint_pos) + squeeze, np.asarray(reference.wrist_pos),
                             np.asarray(reference.wrist_quat), wrist_pos, wrist_quat, config=config, lo=lo,
                             hi=hi)  # fmt: skip


class _Planner:
    """The warm start shared by both planners: each env's last plan, shifted one step per control step."""

    def __init__(self, config: CEMConfig, weights: CostWeights, hands: Sequence[Hand], seed: int):
        self.config, self.weights = config, weights
        self.rng = np.random.default_rng(seed)
        self.lo = np.stack([h.dof_lower for h in hands])
        self.hi = np.stack([h.dof_upper for h in hands])
        self.tip_links = torch.tensor([h.tip_indices for h in hands])
        self._plan: np.ndarray | None = None

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        """Forget the plans of ``env_ids`` (all by default): their next plan starts from holding still."""
        if self._plan is None or env_ids is None or np.max(env_ids, initial=-1) >= len(self._plan):
            self._plan = None  # (a new batch of envs: every plan starts afresh)
        else:
            self._plan[np.asarray(env_ids)] = np.nan

    def _start(self, joint_targets: np.ndarray, prior: np.ndarray | None = None) -> np.ndarray:
        """The CEM's start: ``prior (N, 56)`` held over the horizon where given, else each env's last plan
        shifted a step (holding still where it has none)."""
        n, t = len(joint_targets), self.config.horizon
        if prior is not None:
            return np.repeat(np.asarray(prior, np.float64)[:, None], t, axis=1)
        hold = np.repeat(hold_action(joint_targets, self.lo, self.hi)[:, None], t, axis=1)
        if self._plan is None or len(self._plan) != n:
            return hold
        shifted = np.concatenate([self._plan[:, 1:], self._plan[:, -1:]], axis=1)
        fresh = np.isnan(shifted).any(axis=(1, 2))
        shifted[fresh] = hold[fresh]
        return shifted

    def _finish(self, plan: np.ndarray) -> np.ndarray:
        self._plan = plan
        return plan[:, 0].copy()


class WorldModelPlanner(_Planner):
    """CEM with the learned world model: ``act(state (N, 476), goal, joint_targets (N, 2, 22)) → (N, 56)``.

    ``goal``: the demo's reference ``goal_horizon`` steps ahead (batch ``(N,)``); ``joint_targets``: the
    fingers' present position targets (the hold action a fresh plan starts from); ``prior (N, 56)``, if given,
    the action every step of the plan starts from instead (e.g. the command towards the goal). Candidates are
    scored in batches of ``batch_size`` rollouts, in bf16 where ``precision`` resolves to it. ``batch_size`` caps the
    candidates scored in one forward pass."""

    def __init__(self, model: WorldModel, config: CEMConfig, hands: Sequence[Hand], *,
                 weights: CostWeights = CostWeights(), seed: int = 0, batch_size: int = 4096,
                 precision: str = "auto"):  # fmt: skip
        super().__init__(config, weights, hands, seed)
        self.model = model.eval()
        self.batch_size = batch_size
        # bf16 autocast where the CPU runs it natively (AMX, GPUs), else fp32 (dexfuture.models.precision)
        self.bf16 = resolve_precision(precision) == "bf16"

    @torch.no_grad()
    def act(self, state: np.ndarray, goal, joint_targets: np.ndarray, prior: np.ndarray | None = None) -> np.ndarray:
        c = self.config
        state_t = torch.as_tensor(state, dtype=torch.float32)
        goal_t = goal_tensors(goal)

        def cost(samples: np.ndarray) -> np.ndarray:  # (N, S, T, A) → (N, S)
            n, s = samples.shape[:2]
            actions = torch.as_tensor(samples[:, :, : c.rollout_steps], dtype=torch.float32)
            actions = actions.reshape(n * s, -1, ACTION_DIM)
            start = state_t.repeat_interleave(s, dim=0)
            out = []
            for lo in range(0, n * s, self.batch_size):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                    final = self.model.rollout(start[lo : lo + self.batch_size], actions[lo : lo + self.batch_size])
                out.append(final[:, c.goal_horizon - 1].float())
            final = unflatten_state(torch.cat(out).reshape(n, s, -1))
            g = {k: v[:, None] for k, v in goal_t.items()}
            return target_space_cost(final, g, self.tip_links, self.weights).numpy()

        plan, _ = cem_minimize(cost, self._start(joint_targets, prior), c, self.rng)
        return self._finish(plan)


class SimulatorPlanner(_Planner):
    """CEM with MuJoCo as the model: every candidate is simulated from a copy of its env's exact state
    (``mj_getState``/``mj_setState`` of the integration state), its actions decoded as the env decodes them.

    ``act(scenes, datas, goal, joint_targets) → (N, 56)`` for the N envs' scenes and live ``MjData``
    (read, never written). ``num_threads`` physics threads (MuJoCo releases the GIL)."""

    _SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def __init__(self, env_config: EnvConfig, config: CEMConfig, hands: Sequence[Hand], *,
                 weights: CostWeights = CostWeights(), seed: int = 0, num_threads: int = 2):  # fmt: skip
        super().__init__(config, weights, hands, seed)
        self.env_config = planner_env_config(env_config)
        self.hands = tuple(hands)
        self._datas: dict[int, list[mujoco.MjData]] = {}
        self._pool = ThreadPoolExecutor(num_threads) if num_threads > 1 else None
        self.num_threads = num_threads

    def _copies(self, scene: Scene) -> list[mujoco.MjData]:
        key = id(scene.model)
        if key not in self._datas:
            self._datas = {k: v for k, v in list(self._datas.items())[-7:]}  # keep a few scenes' pools
            self._datas[key] = [mujoco.MjData(scene.model) for _ in range(self.config.samples)]
        return self._datas[key]

    def _simulate(self, scene: Scene, state: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Candidates ``(S, T, 56)`` from the integration ``state`` → the scene's pose after T steps, per field
        ``(S, ...)`` (entity fields per hand)."""
        m, copies = scene.model, self._copies(scene)
        s, t = actions.shape[:2]
        out: list[dict | None] = [None] * s

        def run(rows: range) -> None:
            for k in rows:
                d = copies[k]
                mujoco.mj_setState(m, d, state, self._SPEC)  # (mj_step computes what it needs from it)
                for step in range(t):
                    wrist = np.stack([d.qpos[a : a + 7] for a in scene.wrist_qpos_adr])
                    fingers, goal_pos, goal_quat = decode_planner_action(
                        actions[k, step], wrist[:, :3], wxyz_to_xyzw(wrist[:, 3:]), config=self.env_config,
                        lo=self.lo, hi=self.hi)  # fmt: skip
                    scene.set_wrist_goal(d, goal_pos, goal_quat)
                    d.ctrl[scene.actuator_ids.reshape(-1)] = fingers.reshape(-1)
                    mujoco.mj_step(m, d, scene.config.physics_substeps)
                sync_kinematics(m, d)  # the poses of the last step (the decoding above reads qpos only)
                pose = scene.read_pose(d, anchors=False)
                out[k] = {f: pose[f] for f in ("wrist_pos", "wrist_quat", "link_pos")} | {
                    "entity_pos": pose["entity_pos"][:2], "entity_quat": pose["entity_quat"][:2]}

        chunks = [range(i, s, self.num_threads) for i in range(self.num_threads)]
        if self._pool is None:
            run(range(s))
        else:
            list(self._pool.map(run, chunks))
        return {f: np.stack([o[f] for o in out]) for f in out[0]}

    def act(self, scenes: Sequence[Scene], datas: Sequence[mujoco.MjData], goal, joint_targets: np.ndarray,
            prior: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        c = self.config
        states = []
        for scene, d in zip(scenes, datas):
            buf = np.empty(mujoco.mj_stateSize(scene.model, self._SPEC))
            mujoco.mj_getState(scene.model, d, buf, self._SPEC)
            states.append(buf)
        goal_t = goal_tensors(goal)

        def cost(samples: np.ndarray) -> np.ndarray:
            costs = []
            for i, scene in enumerate(scenes):
                final = self._simulate(scene, states[i], samples[i, :, : c.rollout_steps])
                pred = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in final.items()}
                g = {k: v[i : i + 1] for k, v in goal_t.items()}
                costs.append(target_space_cost(pred, g, self.tip_links, self.weights).numpy())
            return np.stack(costs)

        plan, _ = cem_minimize(cost, self._start(joint_targets, prior), c, self.rng)
        return self._finish(plan)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

