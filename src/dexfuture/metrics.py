"""Tracking errors, the failure rule and episode metrics (DESIGN §6).

Per control step, :func:`tracking_errors` compares the live state with the reference frame the env is
tracking. :func:`failed` applies the failure thresholds (:class:`FailureThresholds`), and
:class:`EpisodeMetrics` accumulates, for a batch of N vectorised envs, the per-episode metrics the
paper reports: success (SR), ``E_t`` (cm, tool + object position), ``E_r`` (deg, tool + object
rotation), ``E_j`` (cm, non-tip hand links) and ``E_ft`` (cm, fingertips) — each the mean over *all*
tracked steps of the episode, not only the last one. :func:`summarize` / :func:`group_by_task` turn
per-episode rows into tables.

Step counting: an env's *step index* is the number of updates it received since its episode started
(0 for the first step after reset). Failures count only from step index ``grace_steps`` (default 8)
on, i.e. the first 8 steps of an episode can never fail.

Success (issue 12) is *survival and completion*: an episode survives when it reaches the end of its
reference (minus ``SUCCESS_MARGIN_STEPS``) without failing; it is completed when the task's criterion
(:mod:`dexfuture.completion`, judged by the caller) says the task was done. Besides the error
thresholds, the *missing-contact* rule fails an episode: a fingertip whose reference touches its
hand's entity (reference tip→entity distance ≤ ``CONTACT_REF_M``) while the simulated tip stays more
than ``CONTACT_LOST_M`` further away than the reference's for ``CONTACT_LOST_FRAMES`` consecutive
steps (ManipTrans's rule, with distances from the tip body because the hand model's contacts are
not exposed per frame).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numba
import numpy as np

from dexfuture.spec.hands import TIP_ORDER
from dexfuture.targets import LiveState, Reference

if TYPE_CHECKING:
    from dexfuture.spec.hands import Hand

GRACE_STEPS = 8
SUCCESS_MARGIN_STEPS = 4  # survival = reaching the end of the reference minus 4 steps
TRAIN_THRESHOLD_FACTOR = 1.5
CONTACT_REF_M = 0.010  # reference tip body within this of its entity's surface: the reference touches it
CONTACT_LOST_M = 0.010  # the simulated tip this much further from the surface than the reference's: not touching
CONTACT_LOST_FRAMES = 3  # consecutive steps of a lost contact that fail the episode
FAILURE_REASONS = ("entity_pos", "entity_rot", "tip", "level1", "level2", "contact")

#: Keys of the :func:`tracking_errors` dict and their per-sample shapes (after the batch dims).
ERROR_SHAPES: dict[str, tuple[int, ...]] = {
    "entity_pos_err": (2,),
    "entity_rot_err": (2,),
    "tip_err": (2, 5),
    "link_err": (2, 28),
    "wrist_pos_err": (2,),
    "wrist_rot_err": (2,),
    "level1_err": (2,),
    "level2_err": (2,),
    "non_tip_err": (2,),
}


_LINK_GROUPS: dict[tuple[int, int], tuple[tuple, tuple[np.ndarray, ...]]] = {}
_GROUPS = ("tip", "level1", "level2", "non_tip")


def _link_groups(hands: Sequence[Hand]) -> tuple[np.ndarray, ...]:
    """``(2, K)`` link indices of both hands per group of :data:`_GROUPS` (tips in TIP_ORDER, level-1, level-2,
    non-tip links)."""
    key = (id(hands[0]), id(hands[1]))
    if key not in _LINK_GROUPS:
        groups = ([h.tip_indices for h in hands], [h.level1_links for h in hands],
                  [h.level2_links for h in hands], [h.non_tip_links for h in hands])  # fmt: skip
        for name, per_hand in zip(_GROUPS, groups):
            if len(per_hand[0]) != len(per_hand[1]):
                raise ValueError(f"tracking_errors: the two hands' {name} link groups differ in size")
        _LINK_GROUPS[key] = (tuple(hands), tuple(np.array(g, dtype=np.int64) for g in groups))
    return _LINK_GROUPS[key][1]


def _flat(arr, batch: tuple[int, ...], trail: tuple[int, ...]) -> np.ndarray:
    """``arr (..., *trail)`` broadcast to ``batch`` and flattened to ``(M, *trail)`` float64, contiguous."""
    a = np.asarray(arr, np.float64)
    if a.shape != batch + trail:
        a = np.broadcast_to(a, batch + trail)
    return np.ascontiguousarray(a.reshape((-1, *trail)))


def tracking_errors(reference: Reference | LiveState, live: LiveState, hands: Sequence[Hand]) -> dict:
    """Per-step tracking errors of the live state w.r.t. the reference (batched over ``...``).

    Args:
        reference: the reference frame being tracked (``tip_entity_dist`` is not used).
        live: the current simulator state, batch broadcastable with the reference's.
        hands: ``(hand_right, hand_left)``; their ``tip_indices`` / ``level1_links`` /
            ``level2_links`` / ``non_tip_links`` select the link groups.

    Returns:
        dict of float64 arrays (m and rad):

        - ``entity_pos_err (..., 2)``, ``entity_rot_err (..., 2)``: the hand's entity (0 tool, 1 object)
        - ``tip_err (..., 2, 5)``: fingertip position errors in TIP_ORDER (thumb, index, middle, ring, pinky)
        - ``link_err (..., 2, 28)``: all links, link 0 = wrist
        - ``wrist_pos_err (..., 2)``, ``wrist_rot_err (..., 2)``
        - ``level1_err (..., 2)``, ``level2_err (..., 2)``, ``non_tip_err (..., 2)``: mean link error
          over each hand's level-1 links, level-2 links and non-tip links (1..27 minus the tips)

    Rotation errors are the angle of the relative quaternion (accurate near zero, unlike ``arccos`` of the
    dot product). Computed in one compiled pass over the flattened batch (this runs every env step).
    """
    if len(hands) != 2:
        raise ValueError(f"hands must be (right, left), got {len(hands)}")
    groups = _link_groups(hands)
    batch = np.broadcast_shapes(np.shape(reference.wrist_pos)[:-2], np.shape(live.wrist_pos)[:-2])
    n_links = np.shape(live.link_pos)[-2]
    args = []
    for name, trail in (("link_pos", (2, n_links, 3)), ("wrist_pos", (2, 3)), ("wrist_quat", (2, 4)),
                        ("entity_pos", (2, 3)), ("entity_quat", (2, 4))):  # fmt: skip
        args += [_flat(getattr(reference, name), batch, trail), _flat(getattr(live, name), batch, trail)]
    link_err, entity_pos, wrist_pos, level1, level2, non_tip, rot_sin, rot_cos = _tracking_errors(*args, *groups[1:])
    rot = 2.0 * np.arctan2(rot_sin, rot_cos)  # NumPy's arctan2 (its SIMD one differs from libm's in the last bit)
    link_err = link_err.reshape(batch + link_err.shape[1:])
    tips = groups[0]  # gathered per hand and stacked, the layout whose reductions the episode metrics sum in
    errors = {"link_err": link_err, "tip_err": np.stack([link_err[..., h, tips[h]] for h in range(2)], axis=-2)}
    for name, arr in (("entity_pos_err", entity_pos), ("entity_rot_err", rot[1]), ("wrist_pos_err", wrist_pos),
                      ("wrist_rot_err", rot[0]), ("level1_err", level1), ("level2_err", level2),
                      ("non_tip_err", non_tip)):  # fmt: skip
        errors[name] = arr.reshape(batch + (2,))
    return errors


@numba.njit(cache=True)
def _dist3(a, b) -> float:
    d0, d1, d2 = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@numba.njit(cache=True)
def _unit_quat(q):
    n = max(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12)
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


@numba.njit(cache=True)
def _rot_half_angle(q_ref, q_cur):
    """``(|xyz|, |w|)`` of ``q_cur ⊗ q_ref⁻¹`` (xyzw, both normalised first, the product normalised too): the
    rotation angle between them is ``2·atan2`` of the pair."""
    ax, ay, az, aw = _unit_quat(q_cur)
    bx, by, bz, bw = _unit_quat(q_ref)
    bx, by, bz = -bx, -by, -bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    x, y, z, w = _unit_quat(np.array([x, y, z, w]))
    return math.sqrt(x * x + y * y + z * z), abs(w)


@numba.njit(cache=True)
def _tracking_errors(r_link, c_link, r_wpos, c_wpos, r_wquat, c_wquat, r_epos, c_epos, r_equat, c_equat,
                     level1, level2, non_tip):  # fmt: skip
    m, _, n_links, _ = c_link.shape
    link_err = np.empty((m, 2, n_links))
    per_hand = np.empty((5, m, 2))  # entity pos, wrist pos, level-1, level-2, non-tip means
    rot_sin = np.empty((2, m, 2))  # [wrist, entity] rotation: |xyz| and |w| of the relative quaternion
    rot_cos = np.empty((2, m, 2))
    for i in range(m):
        for h in range(2):
            for k in range(n_links):
                link_err[i, h, k] = _dist3(r_link[i, h, k], c_link[i, h, k])
            per_hand[0, i, h] = _dist3(r_epos[i, h], c_epos[i, h])
            per_hand[1, i, h] = _dist3(r_wpos[i, h], c_wpos[i, h])
            rot_sin[0, i, h], rot_cos[0, i, h] = _rot_half_angle(r_wquat[i, h], c_wquat[i, h])
            rot_sin[1, i, h], rot_cos[1, i, h] = _rot_half_angle(r_equat[i, h], c_equat[i, h])
            for out, group in ((2, level1), (3, level2), (4, non_tip)):
                acc = 0.0
                for j in range(group.shape[1]):
                    acc += link_err[i, h, group[h, j]]
                per_hand[out, i, h] = acc / group.shape[1]
    return link_err, per_hand[0], per_hand[1], per_hand[2], per_hand[3], per_hand[4], rot_sin, rot_cos


@dataclass(frozen=True)
class FailureThresholds:
    """Failure thresholds (m, rad) of DESIGN §6; an error strictly above its threshold fails.

    Test mode (:meth:`test`, the evaluation setting): entity position 0.058 m, entity rotation 87°;
    fingertips thumb 0.04, index 0.045, middle 0.05, ring 0.06, pinky 0.06 m, each ÷ 0.7; the *mean*
    error of the level-1 links (MCP bodies + thumb CMC) 0.07 / 0.7 m and of the level-2 links (PIP/DIP
    + thumb MCP/IP) 0.08 / 0.7 m. Tips are named by finger: DESIGN lists the reward's tip terms as
    thumb/index/middle/pinky/ring, the thresholds "4/4.5/5/6/6 cm" — ring and pinky share 6 cm, so
    both orders give the same mapping. Train mode (:meth:`train`) multiplies every threshold by a
    factor (default 1.5) so early policies are not cut off too soon.
    """

    entity_pos: float = 0.058
    entity_rot: float = float(np.deg2rad(87.0))
    tip_thumb: float = 0.04 / 0.7
    tip_index: float = 0.045 / 0.7
    tip_middle: float = 0.05 / 0.7
    tip_ring: float = 0.06 / 0.7
    tip_pinky: float = 0.06 / 0.7
    level1: float = 0.07 / 0.7
    level2: float = 0.08 / 0.7
    grace_steps: int = GRACE_STEPS
    contact_lost_m: float = CONTACT_LOST_M  # the missing-contact rule's margin (not scaled by ``train``)

    @classmethod
    def test(cls) -> FailureThresholds:
        """Evaluation thresholds (DESIGN §6 test mode)."""
        return cls()

    @classmethod
    def train(cls, factor: float = TRAIN_THRESHOLD_FACTOR) -> FailureThresholds:
        """Training thresholds: the test thresholds × ``factor`` (looser for ``factor > 1``)."""
        return cls.test().scaled(factor)

    def scaled(self, factor: float) -> FailureThresholds:
        """All distance/angle thresholds × ``factor`` (grace unchanged)."""
        if factor <= 0:
            raise ValueError(f"threshold factor must be positive, got {factor}")
        names = ("entity_pos", "entity_rot", *(f"tip_{f}" for f in TIP_ORDER), "level1", "level2")
        return replace(self, **{n: getattr(self, n) * factor for n in names})

    @property
    def tips(self) -> np.ndarray:
        """``(5,)`` tip thresholds in TIP_ORDER (thumb, index, middle, ring, pinky)."""
        return np.array([getattr(self, f"tip_{f}") for f in TIP_ORDER])

    def tip_by_finger(self) -> dict[str, float]:
        return {f: getattr(self, f"tip_{f}") for f in TIP_ORDER}


def failure_terms(errors: Mapping[str, np.ndarray], thresholds: FailureThresholds) -> dict[str, np.ndarray]:
    """Which criterion fails, per hand: ``{criterion: (..., 2) bool}`` (``tip``: any of the 5 tips)."""
    return {
        "entity_pos": np.asarray(errors["entity_pos_err"]) > thresholds.entity_pos,
        "entity_rot": np.asarray(errors["entity_rot_err"]) > thresholds.entity_rot,
        "tip": np.any(np.asarray(errors["tip_err"]) > thresholds.tips, axis=-1),
        "level1": np.asarray(errors["level1_err"]) > thresholds.level1,
        "level2": np.asarray(errors["level2_err"]) > thresholds.level2,
    }


def failed(
    errors: Mapping[str, np.ndarray], thresholds: FailureThresholds, step: int | np.ndarray | None = None
) -> np.ndarray:
    """``(...)`` bool: any hand fails any criterion (entity pos/rot, any tip, level-1 mean, level-2 mean).

    With ``step`` (int or ``(...)`` step indices since the episode start) the grace rule applies:
    nothing fails while ``step < thresholds.grace_steps``. Without it, the raw per-step test.
    """
    terms = failure_terms(errors, thresholds)
    out = np.zeros(np.shape(terms["entity_pos"])[:-1], dtype=bool)
    for v in terms.values():
        out = out | np.any(v, axis=-1)
    if step is not None:
        out = out & (np.asarray(step) >= thresholds.grace_steps)
    return out


def lost_contacts(ref_tip_dist: np.ndarray, sim_tip_dist: np.ndarray, margin: float = CONTACT_LOST_M) -> np.ndarray:
    """``(..., 2, 5)`` bool: the reference fingertip touches its entity and the simulated one does not
    (more than ``margin`` further away; see the module docstring); distances in m, same shapes."""
    ref = np.asarray(ref_tip_dist, dtype=np.float64)
    return (ref <= CONTACT_REF_M) & (np.asarray(sim_tip_dist, dtype=np.float64) > ref + margin)


class EpisodeMetrics:
    """Accumulates per-episode metrics for ``num_envs`` vectorised envs.

    Call :meth:`update` once per control step with that step's :func:`tracking_errors` (leading axis
    ``(N,)``), the mask of envs that are running and, for the missing-contact rule, the reference's and
    the simulation's fingertip→entity distances. An env's episode ends at its first failure (after the
    grace steps): that step's errors are included, later updates for the env are ignored until
    :meth:`reset`. :meth:`finish` returns the metrics as ``(N,)`` arrays; :meth:`rows` as one dict per
    env for :func:`summarize`.
    """

    def __init__(self, num_envs: int, thresholds: FailureThresholds | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be ≥ 1, got {num_envs}")
        self.num_envs = num_envs
        self.thresholds = thresholds if thresholds is not None else FailureThresholds.test()
        self.reset()

    def reset(self, env_mask: np.ndarray | None = None) -> None:
        """Start new episodes for the envs in ``env_mask`` ``(N,)`` bool (all envs if None)."""
        n = self.num_envs
        if env_mask is None:
            self.steps = np.zeros(n, dtype=np.int64)
            self.failed_at = np.full(n, -1, dtype=np.int64)
            self.failed_by = np.full(n, -1, dtype=np.int64)  # index into FAILURE_REASONS
            self.lost_frames = np.zeros((n, 2, 5), dtype=np.int64)  # consecutive steps each tip's contact is lost
            self._sums = {k: np.zeros(n) for k in ("E_t", "E_r", "E_j", "E_ft")}
            return
        m = np.asarray(env_mask, dtype=bool)
        self.steps[m] = 0
        self.failed_at[m] = -1
        self.failed_by[m] = -1
        self.lost_frames[m] = 0
        for v in self._sums.values():
            v[m] = 0.0

    def get_state(self) -> dict:
        return {
            "steps": self.steps.copy(), "failed_at": self.failed_at.copy(), "failed_by": self.failed_by.copy(),
            "lost_frames": self.lost_frames.copy(), "sums": {k: v.copy() for k, v in self._sums.items()},
        }  # fmt: skip

    def set_state(self, state: Mapping) -> None:
        self.steps = np.array(state["steps"], copy=True)
        self.failed_at = np.array(state["failed_at"], copy=True)
        n = self.num_envs  # the last two are absent from states written before the missing-contact rule
        self.failed_by = np.array(state.get("failed_by", np.where(self.failed_at >= 0, 0, -1)), copy=True)
        self.lost_frames = np.array(state.get("lost_frames", np.zeros((n, 2, 5), np.int64)), copy=True)
        self._sums = {k: np.array(v, copy=True) for k, v in state["sums"].items()}

    @property
    def done(self) -> np.ndarray:
        """``(N,)`` bool: the env's episode ended by failure."""
        return self.failed_at >= 0

    def update(
        self,
        errors: Mapping[str, np.ndarray],
        active_mask: np.ndarray | None = None,
        tip_dist: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Add one control step.

        Args:
            errors: :func:`tracking_errors` output with batch ``(N,)`` (or no batch dim when N = 1).
            active_mask: ``(N,)`` bool, envs that stepped (default: all). Envs already failed are
                skipped regardless.
            tip_dist: ``(reference, simulated)`` fingertip→entity distances ``(N, 2, 5)`` m for the
                missing-contact rule (None: the rule is not applied).

        Returns:
            ``(N,)`` bool, envs that failed at this step (use it to terminate them).
        """
        n = self.num_envs
        err = {k: np.asarray(errors[k], dtype=np.float64) for k in ERROR_SHAPES if k in errors}
        for k, v in err.items():
            if v.ndim == len(ERROR_SHAPES[k]):
                err[k] = v = v[None]
            if v.shape != (n, *ERROR_SHAPES[k]):
                raise ValueError(f"errors[{k!r}]: expected shape ({n}, {ERROR_SHAPES[k]}), got {v.shape}")
        active = np.ones(n, dtype=bool) if active_mask is None else np.asarray(active_mask, dtype=bool)
        active = active & ~self.done

        self._sums["E_t"] += np.where(active, err["entity_pos_err"].mean(-1), 0.0)
        self._sums["E_r"] += np.where(active, err["entity_rot_err"].mean(-1), 0.0)
        self._sums["E_j"] += np.where(active, err["non_tip_err"].mean(-1), 0.0)
        self._sums["E_ft"] += np.where(active, err["tip_err"].mean((-2, -1)), 0.0)

        grace_over = self.steps >= self.thresholds.grace_steps
        terms = failure_terms(err, self.thresholds)
        reasons = [np.any(terms[k], axis=-1) for k in FAILURE_REASONS[:-1]]
        if tip_dist is not None:
            lost = lost_contacts(*(np.asarray(d).reshape(n, 2, 5) for d in tip_dist), self.thresholds.contact_lost_m)
            self.lost_frames = np.where(active[:, None, None] & lost, self.lost_frames + 1, 0)
            reasons.append(np.any(self.lost_frames >= CONTACT_LOST_FRAMES, axis=(1, 2)))
        else:
            reasons.append(np.zeros(n, dtype=bool))
        reason = np.stack(reasons, axis=-1)  # (N, R)
        fail_now = active & grace_over & reason.any(-1)
        self.failed_at = np.where(fail_now, self.steps, self.failed_at)
        self.failed_by = np.where(fail_now, np.argmax(reason, axis=-1), self.failed_by)
        self.steps = self.steps + active
        return fail_now

    def finish(
        self,
        reached_step: np.ndarray | int | None = None,
        ref_length: np.ndarray | int | None = None,
        completed: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Per-env episode metrics, each ``(N,)``.

        Args:
            reached_step: progress index each env reached (number of reference frames advanced since
                frame 0). Default: the number of tracked steps.
            ref_length: number of frames of each env's reference (required).
            completed: ``(N,)`` bool, the task-completion verdicts (None: not judged, success = survival).

        Returns:
            ``survived`` (bool: not failed and ``reached_step ≥ ref_length − 1 − 4``, both hands — the
            failure test already covers both), ``completed``, ``success`` (= survived and completed),
            ``E_t`` cm, ``E_r`` deg, ``E_j`` cm, ``E_ft`` cm (means over the tracked steps; NaN for an env
            with none), ``steps`` (int), ``failed_at`` (int step index, −1 when the env did not fail),
            ``failed_by`` (index into ``FAILURE_REASONS``, −1).
        """
        if ref_length is None:
            raise ValueError("finish needs ref_length (frames in each env's reference)")
        reached = self.steps if reached_step is None else np.asarray(reached_step)
        target_step = np.asarray(ref_length) - 1 - SUCCESS_MARGIN_STEPS
        survived = np.broadcast_to(~self.done & (reached >= target_step), (self.num_envs,)).copy()
        done_task = np.ones(self.num_envs, bool) if completed is None else np.asarray(completed, dtype=bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            denom = np.where(self.steps > 0, self.steps, np.nan)
            out = {
                "survived": survived,
                "completed": done_task.copy(),
                "success": survived & done_task,
                "E_t": 100.0 * self._sums["E_t"] / denom,
                "E_r": np.rad2deg(self._sums["E_r"] / denom),
                "E_j": 100.0 * self._sums["E_j"] / denom,
                "E_ft": 100.0 * self._sums["E_ft"] / denom,
                "steps": self.steps.copy(),
                "failed_at": self.failed_at.copy(),
                "failed_by": self.failed_by.copy(),
            }
        return out

    def rows(
        self,
        reached_step: np.ndarray | int | None = None,
        ref_length: np.ndarray | int | None = None,
        task: Sequence[str] | str | None = None,
        completed: np.ndarray | None = None,
    ) -> list[dict[str, Any]]:
        """:meth:`finish` as one plain dict per env (``failed_at`` / ``failed_by`` None when it did not fail)."""
        return episode_rows(self.finish(reached_step, ref_length, completed), task)


def episode_rows(result: Mapping[str, np.ndarray], task: Sequence[str] | str | None = None) -> list[dict]:
    """Split an :meth:`EpisodeMetrics.finish` result into per-env rows of Python scalars."""
    n = len(result["success"])
    tasks = [task] * n if task is None or isinstance(task, str) else list(task)
    if len(tasks) != n:
        raise ValueError(f"got {len(tasks)} task names for {n} envs")
    rows = []
    for i in range(n):
        fa = int(result["failed_at"][i])
        fb = int(result["failed_by"][i]) if "failed_by" in result else -1
        row = {
            "success": bool(result["success"][i]),
            **{k: bool(result[k][i]) for k in ("survived", "completed") if k in result},
            **{k: float(result[k][i]) for k in ("E_t", "E_r", "E_j", "E_ft")},
            "steps": int(result["steps"][i]),
            "failed_at": None if fa < 0 else fa,
            "failed_by": None if fa < 0 or fb < 0 else FAILURE_REASONS[fb],
        }
        if tasks[i] is not None:
            row["task"] = tasks[i]
        rows.append(row)
    return rows


METRIC_KEYS = ("E_t", "E_r", "E_j", "E_ft")


def summarize(rows: Iterable[Mapping[str, Any]], success_only_errors: bool = False) -> dict[str, float]:
    """Average episodes: ``{"episodes", "SR" (%), "E_t", "E_r", "E_j", "E_ft", "steps"}``, plus
    ``"survival"`` and ``"completion"`` (%) when every row has them.

    Errors are the mean of the per-episode means over all episodes (NaN-aware), or only over the
    successful ones with ``success_only_errors``.
    """
    rows = list(rows)
    n = len(rows)
    if n == 0:
        nan = float("nan")
        return {"episodes": 0, "SR": nan, **{k: nan for k in METRIC_KEYS}, "steps": nan}
    success = np.array([as_flag(r["success"]) for r in rows])
    pick = success if success_only_errors else np.ones(n, dtype=bool)
    out: dict[str, float] = {"episodes": n, "SR": 100.0 * float(success.mean())}
    for key, name in (("survived", "survival"), ("completed", "completion")):
        if all(r.get(key) is not None and r.get(key) != "" for r in rows):
            out[name] = 100.0 * float(np.mean([as_flag(r[key]) for r in rows]))
    for k in METRIC_KEYS:
        vals = np.array([r[k] for r in rows], dtype=np.float64)[pick]
        vals = vals[~np.isnan(vals)]
        out[k] = float(vals.mean()) if vals.size else float("nan")
    out["steps"] = float(np.mean([r["steps"] for r in rows]))
    return out


def as_flag(value: Any) -> bool:
    """An episode row's outcome flag as a bool; rows read back from a CSV hold ``"True"`` / ``"False"``."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("true", "1"):
            return True
        if text in ("false", "0"):
            return False
        raise ValueError(f"episode outcome {value!r} is not a boolean")
    return bool(value)


def group_by_task(
    rows: Iterable[Mapping[str, Any]], key: str = "task", success_only_errors: bool = False
) -> dict[str, dict[str, float]]:
    """Per-task tables: ``{task: summarize(rows of that task)}``, tasks in first-seen order."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r[key], []).append(r)
    return {t: summarize(g, success_only_errors) for t, g in groups.items()}
