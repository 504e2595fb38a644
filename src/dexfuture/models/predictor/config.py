"""The future-state predictor's configuration (paper §3.2 and appendix; DESIGN §8).

One dataclass holds the architecture, the input geometry (feature grid of the frozen encoder, stored
image size, entity/anchor slots) and the loss weights, so a checkpoint's ``config.json`` alone rebuilds
the model. Input normalisation constants (``pos_center``/``pos_scale``/``vel_scale``) are set from the
training data's ``stats.json`` when training starts and travel with the checkpoint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

NUM_HAND_LINKS = 28  # per hand (link 0 = wrist)
NUM_LINK_TOKENS = 2 * NUM_HAND_LINKS  # N_ℓ = 56
NUM_TOKENS = NUM_LINK_TOKENS + 2  # + tool + object = 58
TOOL_TOKEN, OBJECT_TOKEN = NUM_LINK_TOKENS, NUM_LINK_TOKENS + 1
#: horizon schedules of the paper (Table 3): control steps ahead
HORIZON_SCHEDULES = {
    "h8": tuple(range(0, 9, 1)),
    "h16": tuple(range(0, 17, 2)),
    "h24": tuple(range(0, 25, 3)),
}


@dataclass
class PredictorConfig:
    # frozen encoder whose cached features the model reads
    encoder: str = "efficientnet_lite0"
    feature_dim: int = 112  # C of the encoder's grid
    feature_grid: tuple = (14, 14)  # (h, w) cells
    image_size: tuple = (224, 224)  # (H, W) px of the stored frames the uv coordinates refer to
    use_vision: bool = True  # False: the "no visual features" ablation (same model, visual terms removed)
    # training only: probability that a window's visual terms are dropped (the window is tokenised as the
    # no-vision model would), so the state pathway stays a complete predictor and vision adds to it
    vision_dropout: float = 0.0
    # scene
    entity_slots: int = 4  # E_max
    num_anchors: int = 16  # A per entity
    bps_dim: int = 128
    entity_of_hand: tuple = (0, 1)  # entity slot whose state is each hand's reference entity (right → tool)
    # structured tokens
    token_dim: int = 256  # d
    window: int = 5  # Ω: window × window patches around each projected link
    fourier_bands: int = 6
    tokenizer_heads: int = 8
    # horizon-conditioned transformer
    history: int = 8  # K: the model sees K + 1 frames
    # task clock (a deviation from the paper, which has none; 0 = off): the model also reads the control
    # steps since the task began, saturating at clock_steps. Without it a hand at rest at the start (every
    # demo closes its grasp in its first 20–36 steps) looks like a hand held still later, and the predictor
    # forecasts no motion there; in closed loop the hands then never start (docs/hierarchy.md)
    clock_steps: int = 0
    horizons: tuple = HORIZON_SCHEDULES["h16"]
    hidden_dim: int = 384
    num_layers: int = 4
    num_heads: int = 8
    ff_ratio: float = 4.0
    # input normalisation (world frame): position ↦ (x − pos_center) / pos_scale, velocity ↦ v / vel_scale
    pos_center: tuple = (0.0, -0.07, 0.8)
    pos_scale: float = 0.2
    vel_scale: float = 0.5
    ang_vel_scale: float = 2.0
    # loss weights (appendix "Predictor Training Objective")
    loss_latent: float = 0.1  # λ_z
    loss_state: float = 1.0  # λ_state
    loss_target: float = 1.0  # λ_target
    state_link: float = 1.0  # links vs scene weighted separately
    state_scene: float = 1.0
    state_x: float = 1.0
    state_u: float = 1.0
    state_v: float = 0.5
    target_weights: dict = field(
        default_factory=lambda: {
            "wrist_pos": 1.0,
            "wrist_quat": 1.0,
            "wrist_lin_vel": 0.5,
            "wrist_ang_vel": 0.5,
            "link_pos": 1.0,
            "link_vel": 0.5,
            "entity_pos": 1.0,
            "entity_quat": 1.0,
            "entity_lin_vel": 0.5,
            "entity_ang_vel": 0.5,
            "tip_entity_dist": 1.0,
            "joint_pos": 1.0,
        }
    )

    def __post_init__(self) -> None:
        self.feature_grid = tuple(int(v) for v in self.feature_grid)
        self.image_size = tuple(int(v) for v in self.image_size)
        self.horizons = tuple(int(h) for h in self.horizons)
        self.entity_of_hand = tuple(int(e) for e in self.entity_of_hand)
        self.pos_center = tuple(float(v) for v in self.pos_center)
        if list(self.horizons) != sorted(set(self.horizons)) or not self.horizons or self.horizons[0] < 0:
            raise ValueError(f"PredictorConfig.horizons: expected strictly increasing steps ≥ 0, got {self.horizons}")
        if self.token_dim % self.tokenizer_heads or self.hidden_dim % self.num_heads:
            raise ValueError("PredictorConfig: token_dim / hidden_dim must be divisible by their head counts")
        if not 0.0 <= self.vision_dropout < 1.0:
            raise ValueError(f"PredictorConfig.vision_dropout: expected a probability in [0, 1), "
                             f"got {self.vision_dropout}")  # fmt: skip
        if self.clock_steps < 0:
            raise ValueError(f"PredictorConfig.clock_steps: expected ≥ 0 (0 = no clock), got {self.clock_steps}")
        if self.history < 0:
            raise ValueError(f"PredictorConfig.history: expected ≥ 0, got {self.history}")

    @property
    def num_frames(self) -> int:
        return self.history + 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PredictorConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"PredictorConfig: unknown fields {unknown}")
        return cls(**data)
