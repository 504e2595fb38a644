"""Retargeting MANO keypoints to our MANO-topology hand: wrist pose + 22 joint angles per frame.

Per frame, a weighted least-squares fit of our hand's links to the 21 MANO keypoints (16 joints, 5 tips;
:data:`KEYPOINT_LINKS` says which link stands for which keypoint), fingertips weighted more (thumb 25,
index 20, middle 10, ring 7, pinky 5; joints 1), solved by damped Gauss–Newton (Levenberg–Marquardt)
on the torch FK with joint limits enforced by projection. Frames are solved in batches of ``chunk``
consecutive frames; each batch starts from the previous batch's last solution (warm start) and its
wrists from a rigid fit of the palm keypoints, and a weak prior keeps unobservable joints at the warm
start. The residual per keypoint is returned so a conversion can report how well the hand fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dexfuture.data.oakink2.hand_fk import HandKinematics
from dexfuture.geometry.rotations import mat_to_quat

# our link for each MANO keypoint: wrist, index 1-3, middle 1-3, pinky 1-3, ring 1-3, thumb 1-3, then the
# tips thumb, index, middle, ring, pinky (MCP / CMC keypoints ↔ the last body of the joint's DoF chain)
KEYPOINT_LINKS = (0, 2, 3, 4, 7, 8, 9, 12, 13, 14, 17, 18, 19, 23, 25, 26, 27, 5, 10, 20, 15)
TIP_WEIGHTS = {"thumb": 25.0, "index": 20.0, "middle": 10.0, "ring": 7.0, "pinky": 5.0}
KEYPOINT_WEIGHTS = np.array([1.0] * 16 + [TIP_WEIGHTS[f] for f in ("thumb", "index", "middle", "ring", "pinky")])
PALM_KEYPOINTS = (0, 1, 4, 7, 10)  # wrist and the four finger MCPs: a rigid set for the wrist's first guess
KEYPOINT_NAMES = ("wrist", "index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1", "pinky2",
                  "pinky3", "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3", "thumb_tip", "index_tip",
                  "middle_tip", "ring_tip", "pinky_tip")  # fmt: skip


@dataclass(frozen=True)
class RetargetConfig:
    chunk: int = 32  # frames solved together (each chunk warm-starts from the previous one's last frame)
    first_iterations: int = 40  # LM iterations of the first chunk (cold start)
    iterations: int = 25  # LM iterations of every later chunk
    # m² per rad²: pull of the warm start on joints the keypoints do not fix (1 rad off costs as much as a
    # 0.03 mm residual; 1e-6 already biased a nearly straight thumb's twist by 0.1 rad on the fixture)
    prior_weight: float = 1e-9
    initial_damping: float = 1e-3
    tolerance: float = 1e-12  # stop when no frame's weighted cost (m²) drops by more than this in an iteration


@dataclass
class RetargetResult:
    """Per frame (T): the fitted hand and how far each keypoint stays from its link."""

    wrist_pos: np.ndarray  # (T, 3) m
    wrist_quat: np.ndarray  # (T, 4) xyzw
    joint_pos: np.ndarray  # (T, 22) rad
    link_pos: np.ndarray  # (T, 28, 3) m
    residual_m: np.ndarray  # (T, 21) distance keypoint ↔ link, KEYPOINT_NAMES order

    def summary_mm(self) -> dict:
        """Mean and max residual (mm) per keypoint and over the tips: what a conversion reports."""
        res = 1000 * self.residual_m
        return {
            "mean_mm": {n: round(float(v), 3) for n, v in zip(KEYPOINT_NAMES, res.mean(axis=0))},
            "max_mm": {n: round(float(v), 3) for n, v in zip(KEYPOINT_NAMES, res.max(axis=0))},
            "tip_mean_mm": round(float(res[:, 16:].mean()), 3),
            "tip_max_mm": round(float(res[:, 16:].max()), 3),
            "all_mean_mm": round(float(res.mean()), 3),
        }


def _skew(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1), torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)  # fmt: skip


def _exp_so3(w: torch.Tensor) -> torch.Tensor:
    """Exact rotation of rotation vectors ``(..., 3)`` (no gradient needed)."""
    theta = w.norm(dim=-1, keepdim=True)[..., None].clamp_min(1e-12)
    k = _skew(w) / theta
    return torch.eye(3, dtype=w.dtype) + torch.sin(theta) * k + (1 - torch.cos(theta)) * (k @ k)


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``R`` and translation ``t`` minimising ``|R source + t − target|`` over points ``(N, 3)``."""
    cs, ct = source.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((source - cs).T @ (target - ct))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, ct - r @ cs


class Retargeter:
    """Fits :class:`HandKinematics` ``fk`` to keypoint sequences (see the module doc)."""

    def __init__(self, fk: HandKinematics, config: RetargetConfig = RetargetConfig()):
        self.fk = fk
        self.config = config
        dt = fk.dtype
        self.links = torch.tensor(KEYPOINT_LINKS)
        self.sqrt_w = torch.as_tensor(np.sqrt(KEYPOINT_WEIGHTS), dtype=dt)
        zero = torch.zeros(fk.hand.num_dofs, dtype=dt)
        rest, _ = fk(torch.zeros(3, dtype=dt), torch.eye(3, dtype=dt), zero)
        self.rest_keypoints = rest[self.links].numpy()  # (21, 3) palm frame, joints at zero

    def _residual(self, pos, rot, q, target, q_prior) -> torch.Tensor:
        link_pos, _ = self.fk(pos, rot, q)
        kp = (link_pos[..., self.links, :] - target) * self.sqrt_w[:, None]
        prior = (q - q_prior) * float(np.sqrt(self.config.prior_weight))
        return torch.cat([kp.flatten(-2), prior], -1)

    def _jacobian(self, pos, rot, q) -> torch.Tensor:
        """Analytic ``∂ residual / ∂ (δp, δω, δq)`` with the wrist rotation perturbed as ``R exp([δω]×)``."""
        link_pos, link_rot = self.fk(pos, rot, q)
        kp = link_pos[:, self.links]  # (B, 21, 3)
        n, k = kp.shape[:2]
        d_pos = torch.eye(3, dtype=pos.dtype).expand(n, k, 3, 3)
        d_rot = -_skew(kp - pos[:, None]) @ rot[:, None]  # (B, 21, 3, 3)
        d_q = self.fk.joint_jacobian(link_pos, link_rot)[:, self.links]  # (B, 21, 3, 22)
        j_kp = torch.cat([d_pos, d_rot, d_q], -1) * self.sqrt_w[:, None, None]
        nq = q.shape[-1]
        j_prior = torch.cat([torch.zeros(nq, 6, dtype=pos.dtype), torch.eye(nq, dtype=pos.dtype)], -1)
        j_prior = (j_prior * float(np.sqrt(self.config.prior_weight))).expand(n, nq, 6 + nq)
        return torch.cat([j_kp.reshape(n, 3 * k, 6 + nq), j_prior], 1)

    def _solve(self, pos, rot, q, target, q_prior, iterations: int):
        lo, hi = self.fk.dof_lower, self.fk.dof_upper
        n = pos.shape[0]
        mu = torch.full((n,), self.config.initial_damping, dtype=pos.dtype)
        r = self._residual(pos, rot, q, target, q_prior)
        cost = (r * r).sum(-1)
        for _ in range(iterations):
            j = self._jacobian(pos, rot, q)  # (B, M, 28)
            a = j.transpose(1, 2) @ j
            g = (j.transpose(1, 2) @ r[..., None])[..., 0]
            diag = torch.diagonal(a, dim1=1, dim2=2)
            damped = a + torch.diag_embed(mu[:, None] * (diag + 1e-9))
            step = -torch.linalg.solve(damped, g)
            pos_n = pos + step[:, :3]
            rot_n = rot @ _exp_so3(step[:, 3:6])
            q_n = torch.minimum(torch.maximum(q + step[:, 6:], lo), hi)
            r_n = self._residual(pos_n, rot_n, q_n, target, q_prior)
            cost_n = (r_n * r_n).sum(-1)
            better = cost_n < cost
            gain = torch.where(better, cost - cost_n, torch.zeros_like(cost)).max()
            b3, b33 = better[:, None], better[:, None, None]
            pos, rot, q = torch.where(b3, pos_n, pos), torch.where(b33, rot_n, rot), torch.where(b3, q_n, q)
            r, cost = torch.where(b3, r_n, r), torch.where(better, cost_n, cost)
            mu = torch.where(better, mu / 3, mu * 4).clamp(1e-9, 1e6)
            if gain < self.config.tolerance and bool((mu < 1.0).all()):  # converged (not merely over-damped)
                break
        return pos, rot, q

    def wrist_guess(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigid fit of the palm keypoints to our rest palm → wrist positions (T, 3), rotations (T, 3, 3)."""
        pos, rot = [], []
        for kp in keypoints:
            r, t = kabsch(self.rest_keypoints[list(PALM_KEYPOINTS)], kp[list(PALM_KEYPOINTS)])
            pos.append(t)
            rot.append(r)
        return np.array(pos), np.array(rot)

    def __call__(self, keypoints: np.ndarray, *, progress=None) -> RetargetResult:
        """``keypoints (T, 21, 3)`` m (MANO order, then tips) → :class:`RetargetResult`."""
        keypoints = np.asarray(keypoints, dtype=np.float64)
        if keypoints.ndim != 3 or keypoints.shape[1:] != (21, 3):
            raise ValueError(f"retarget: keypoints must be (T, 21, 3), got {keypoints.shape}")
        dt = self.fk.dtype
        t_len = len(keypoints)
        guess_pos, guess_rot = self.wrist_guess(keypoints)
        q_warm = torch.zeros(self.fk.hand.num_dofs, dtype=dt).clamp(self.fk.dof_lower, self.fk.dof_upper)
        out_pos, out_rot, out_q = [], [], []
        cfg = self.config
        for start in range(0, t_len, cfg.chunk):
            sl = slice(start, min(start + cfg.chunk, t_len))
            n = sl.stop - sl.start
            target = torch.as_tensor(keypoints[sl], dtype=dt)
            q0 = q_warm.expand(n, -1).clone()
            pos, rot, q = self._solve(
                torch.as_tensor(guess_pos[sl], dtype=dt), torch.as_tensor(guess_rot[sl], dtype=dt), q0, target,
                q0.clone(), cfg.first_iterations if start == 0 else cfg.iterations,
            )  # fmt: skip
            out_pos.append(pos)
            out_rot.append(rot)
            out_q.append(q)
            q_warm = q[-1]
            if progress is not None:
                progress(n)
        pos, rot, q = torch.cat(out_pos), torch.cat(out_rot), torch.cat(out_q)
        with torch.no_grad():
            link_pos, _ = self.fk(pos, rot, q)
        link_np = link_pos.numpy()
        residual = np.linalg.norm(link_np[:, list(KEYPOINT_LINKS)] - keypoints, axis=-1)
        return RetargetResult(
            wrist_pos=pos.numpy(), wrist_quat=mat_to_quat(rot.numpy()), joint_pos=q.numpy(), link_pos=link_np,
            residual_m=residual,
        )  # fmt: skip
