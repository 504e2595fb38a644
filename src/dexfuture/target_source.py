"""The seam between an env and whatever supplies the policy's target (DESIGN §1, §9).

A target source never holds the env. At every control step the env builds a :class:`TargetView` — a
narrow, batched, read-only picture of that step — and asks the source for the :class:`Reference` each
env should track next (``None``: no target). The source says up front what it needs
(:class:`SourceNeeds`): the privileged demo reference (only the ``demo`` oracle), a history of live
states, a history of the structured scene frames a predictor reads (:data:`SCENE_FRAME_FIELDS`: every
entity slot, anchors and image projections, named as the dataset names them), egocentric RGB frames.
The view carries exactly that, so a predictor, a planner or a converted recording plugs in without
reaching into MuJoCo, and a source can be written and tested without importing ``dexfuture.sim`` at all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dexfuture.targets import LiveState, Reference

#: per-frame fields of ``TargetView.scene_frames``: name → (trailing shape, unit); ``E`` entity slots,
#: ``A`` anchors per entity. World frame, xyzw quaternions; uv in px of the view's RGB frames (``rgb_size``;
#: of the scene's egocentric camera when the source asks for no RGB), u right, v down. The same names and
#: meanings as the dataset's frame fields (``dexfuture.data.schema``), so a model trained on recorded
#: demos reads the live scene unchanged.
SCENE_FRAME_FIELDS: dict[str, tuple[tuple, str]] = {
    "link_pos": ((2, 28, 3), "m"),
    "link_vel": ((2, 28, 3), "m/s"),
    "link_uv": ((2, 28, 2), "px"),
    "wrist_quat": ((2, 4), "xyzw"),
    "wrist_ang_vel": ((2, 3), "rad/s"),
    "joint_pos": ((2, 22), "rad"),
    "tip_entity_dist": ((2, 5), "m"),
    "entity_pos": (("E", 3), "m"),
    "entity_quat": (("E", 4), "xyzw"),
    "entity_lin_vel": (("E", 3), "m/s"),
    "entity_ang_vel": (("E", 3), "rad/s"),
    "entity_uv": (("E", 2), "px"),
    "anchor_pos": (("E", "A", 3), "m"),
    "anchor_uv": (("E", "A", 2), "px"),
}
#: per-episode fields of ``TargetView.scene_entities`` (``(N, E, ...)``): slot validity, type (0 tool,
#: 1 object), BPS geometry
SCENE_ENTITY_FIELDS = ("entity_valid", "entity_type", "entity_bps")


@dataclass(frozen=True)
class SourceNeeds:
    """What a source asks the env to put into its view.

    - ``demo_reference``: privileged access to the demonstration's own reference (the oracle).
    - ``demo_episode``: which recorded demo each env replays (its dataset index), for a source that reads
      the demo's own recorded observations (a predictor trained on them, run on them: the first of the
      paper's two policy-training stages).
    - ``state_history``: number of past live states besides the current one (K; the view holds K + 1).
    - ``scene_history``: number of past scene frames (:data:`SCENE_FRAME_FIELDS`) besides the current one.
    - ``rgb_history``: number of past egocentric RGB frames besides the current one (K; 0 with
      ``rgb=False``) of ``rgb_size`` px; rendering costs milliseconds per env, so only sources that need
      pixels ask.
    """

    demo_reference: bool = False
    demo_episode: bool = False
    state_history: int = 0
    scene_history: int | None = None
    rgb: bool = False
    rgb_history: int = 0
    rgb_size: int = 224  # px, square frames

    def __post_init__(self) -> None:
        if self.state_history < 0 or self.rgb_history < 0 or (self.scene_history or 0) < 0:
            raise ValueError(f"SourceNeeds: histories must be ≥ 0, got {self.state_history}, {self.scene_history}, "
                             f"{self.rgb_history}")  # fmt: skip
        if self.rgb_history and not self.rgb:
            raise ValueError("SourceNeeds: rgb_history > 0 needs rgb=True")


@dataclass(frozen=True, eq=False)
class TargetView:
    """One control step as a target source sees it, batched over ``N`` envs.

    - ``frame (N,)``: reference frame index the sim state corresponds to; ``target_frame (N,)`` the frame
      the target is for (``frame + lookahead``); ``episode_length (N,)`` frames in each env's reference.
    - ``live``: :class:`LiveState` with batch ``(N,)`` (world frame, m, rad, xyzw).
    - ``entity_bps (N, 2, 128)``: BPS of each hand's entity (right → tool, left → object).
    - ``task (N,)``: task name of each env's episode; ``episode_start (N,)`` bool: the env started an
      episode since the last view (its histories hold only that episode).
    - ``demo_reference(frames (N,)) -> Reference``: the demo's reference at per-env frames (clamped to the
      episode) — present only for a source whose needs say ``demo_reference``.
    - ``judged_frame (N,)``: the reference frame the state is judged against — the env's progress pointer
      under time-aligned judging, ``frame`` under the clock's — present with ``demo_reference``.
    - ``demo_episode (N,)``: dataset index of the demo each env replays — present only when asked for.
    - ``state_history``: :class:`LiveState` with batch ``(N, K + 1)``, oldest first, the last entry is
      ``live`` (at an episode start the first state repeated) — present when asked for.
    - ``scene_frames``: {name: ``(N, K + 1, ...)``} of :data:`SCENE_FRAME_FIELDS`, oldest first, and
      ``scene_entities``: {name: ``(N, E, ...)``} of :data:`SCENE_ENTITY_FIELDS` — present when asked for.
      History entries of an env are one per control step (a second view within the same step, after
      resets, replaces the newest entry instead of adding one); at an episode start the first frame is
      repeated.
    - ``rgb (N, K + 1, H, W, 3)`` uint8 egocentric frames, oldest first, with the camera's
      ``intrinsics (N, 3, 3)`` and world→camera ``extrinsics (N, 4, 4)`` — present when asked for.
    """

    frame: np.ndarray
    target_frame: np.ndarray
    episode_length: np.ndarray
    live: LiveState
    entity_bps: np.ndarray
    task: tuple[str, ...]
    episode_start: np.ndarray
    demo_reference: Callable[[np.ndarray], Reference] | None = None
    judged_frame: np.ndarray | None = None
    demo_episode: np.ndarray | None = None
    state_history: LiveState | None = None
    scene_frames: dict[str, np.ndarray] | None = None
    scene_entities: dict[str, np.ndarray] | None = None
    rgb: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None

    @property
    def num_envs(self) -> int:
        return len(self.frame)


@runtime_checkable
class TargetSource(Protocol):
    """Supplies the reference each env tracks. ``needs`` is read once, when the env takes the source."""

    name: str
    needs: SourceNeeds

    def reset(self, env_ids: np.ndarray, view: TargetView) -> None:
        """Envs ``env_ids`` started a new episode (``view`` is the first step of it)."""

    def reference(self, view: TargetView) -> Reference | None:
        """Reference of every env for ``view.target_frame`` (batch ``(N,)``), or None for no target.

        A source whose references depend on its own memory (stored predictions, a frame ring) also has
        ``get_state() -> dict`` and ``set_state(dict)``; the env saves and restores it with its own state,
        so a restored env continues bit-identically."""
