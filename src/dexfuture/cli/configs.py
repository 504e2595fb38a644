"""One frozen config per ``dexfuture`` command; the CLI is generated from these fields (``parser.py``).

A field's name is its flag (``per_task`` → ``--per-task``), its type gives the argparse type (``Literal`` →
choices, ``bool`` → a store-true switch), its ``help`` is the ``--help`` text, and its bounds are checked
when the config is built, so a bad value fails with one line before any work — from the command line or
from code (``generate(GenerateCommand(out=..., per_task=0))`` raises the same ``ValueError``).

These configs only say what the user asked for; each command builds the library's own config from them
(``GenerateConfig``, ``TrainConfig``, ``EvalConfig``), so this module imports nothing heavy and ``--help``
stays fast.
"""

from __future__ import annotations

import dataclasses
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any, Literal

Split = Literal["train", "heldout", "all"]
Target = Literal["demo", "none"]
TrainTarget = Literal["demo", "none", "predicted", "demo_reanchored"]
PROTOCOL_EPISODES_PER_TASK = 24  # = dexfuture.eval.protocol's (a test keeps them equal; this module imports nothing)


def arg(
    default: Any = MISSING,
    *,
    help: str,
    at_least: float | None = None,
    at_most: float | None = None,
    above: float | None = None,
    parse: Any = None,
) -> Any:
    """A config field: ``help`` is its ``--help`` text; no ``default`` makes the flag required.

    ``at_least`` / ``at_most`` (inclusive) and ``above`` (strict) are checked on construction (None values
    are not checked); ``parse`` turns the flag's string into the field's value (e.g. a comma list).
    """
    meta = {"help": help, "at_least": at_least, "at_most": at_most, "above": above, "parse": parse}
    return field(default=default, metadata=meta)


def flag_name(field_name: str) -> str:
    return "--" + field_name.replace("_", "-")


def comma_list(text: str) -> tuple[str, ...]:
    """``"a,b,,c"`` → ``("a", "b", "c")``."""
    return tuple(part for part in text.split(",") if part)


@dataclass(frozen=True, kw_only=True)
class Command:
    """Base of every command config: checks each field's bounds on construction."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None or isinstance(value, bool) or not isinstance(value, int | float):
                continue
            low, high, above = f.metadata.get("at_least"), f.metadata.get("at_most"), f.metadata.get("above")
            if low is not None and high is not None:
                if not low <= value <= high:
                    raise ValueError(f"{flag_name(f.name)} must be in [{low}, {high}], got {value}")
            elif low is not None and value < low:
                raise ValueError(f"{flag_name(f.name)} must be ≥ {low}, got {value}")
            elif high is not None and value > high:
                raise ValueError(f"{flag_name(f.name)} must be ≤ {high}, got {value}")
            if above is not None and value <= above:
                raise ValueError(f"{flag_name(f.name)} must be > {above}, got {value}")


_TASKS_HELP = "comma-separated task names, or 'all' (see `dexfuture tasks`)"


def _grasp_squeeze(whose: str = "") -> Any:
    what = ("rad added to every flexion target of the reference when it is driven (the floor's and the policy's "
            "action base; 0 = the suite's: the demos' grip targets as recorded)")
    # default = sim.physics.GRASP_SQUEEZE (a test keeps them equal; this module imports nothing)
    return arg(0.0, at_least=0.0, help=f"{what}; {whose}" if whose else what)


def _min_episodes() -> Any:
    return arg(PROTOCOL_EPISODES_PER_TASK, at_least=1,
               help="episodes per task the protocol scores: a task with fewer gets a WARNING line in the table "
                    "(a smoke test, not the protocol result); a smaller value is allowed and shown in the "
                    "header")  # fmt: skip


def _allow_train_seeds() -> Any:
    return arg(False, help="evaluate even on demo seeds a policy's checkpoint says it trained on (the table "
                           "header says so) instead of failing")  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class TasksCommand(Command):
    """list the registered tasks and their splits"""

    data: Path | None = arg(None, help="also list the tasks of this dataset (e.g. converted OakInk2 tasks)")


@dataclass(frozen=True, kw_only=True)
class ConvertOakInk2Command(Command):
    """convert OakInk2 primitives (task ids such as 083f7@0) into a dataset (docs/oakink2.md)"""

    root: Path = arg(help="OakInk2 folder holding anno_preview/, program/, object_*/ and data/")
    mano: Path = arg(help="folder with MANO_RIGHT.pkl and MANO_LEFT.pkl (mano_v1_2/models or a parent of it)")
    tasks: tuple[str, ...] = arg(help="comma-separated OakInk2 task ids: 5 hex of the sequence hash @ primitive "
                                      "index in program_info order, e.g. 083f7@0,9fc3e@0", parse=comma_list)
    out: Path = arg(help="dataset directory to create")
    camera: str | None = arg(None, help="camera serial or cam_def name whose intrinsics, extrinsics and colour "
                                        "frames are stored (default: the egocentric camera)")
    split: Literal["train", "heldout"] = arg("train", help="demo split of the converted episodes")
    no_rgb: bool = arg(False, help="store no colour frames (projections are still computed)")
    image_size: int = arg(224, help="stored image width = height, px (centre square crop, resized)",
                          at_least=32, at_most=1024)
    overwrite: bool = arg(False, help="replace --out if it exists")
    mano_origin: Literal["wrist", "model"] = arg("wrist", help="what raw_mano's tsl translates: the wrist joint or "
                                                 "the MANO model frame's origin (see docs/oakink2.md)")


@dataclass(frozen=True, kw_only=True)
class GenerateCommand(Command):
    """generate demos of tasks into a dataset directory"""

    tasks: str = arg("all", help=_TASKS_HELP)
    per_task: int = arg(4, help="demos per task (seeds seed..seed+N-1)", at_least=1)
    seed: int = arg(0, help="seed of each task's first demo", at_least=0)
    out: Path = arg(help="dataset directory to create")
    no_rgb: bool = arg(False, help="skip rendering egocentric RGB")
    image_size: int = arg(224, help="egocentric camera width = height, px", at_least=32, at_most=1024)
    overwrite: bool = arg(False, help="replace --out if it exists")
    workers: int = arg(1, help="processes generating demos in parallel", at_least=1)


@dataclass(frozen=True, kw_only=True)
class VideoCommand(Command):
    """mp4 of one episode from the egocentric camera"""

    data: Path = arg(help="dataset directory (generated with RGB)")
    episode: int = arg(0, help="episode index in the dataset", at_least=0)
    out: Path = arg(help="mp4 file to write")


@dataclass(frozen=True, kw_only=True)
class SheetCommand(Command):
    """one PNG with a tool-use frame of every task"""

    data: Path = arg(help="dataset directory (generated with RGB)")
    out: Path = arg(help="PNG file to write")


@dataclass(frozen=True, kw_only=True)
class CheckCommand(Command):
    """plausibility table (penetration, contact) over seeds"""

    tasks: str = arg("all", help=_TASKS_HELP)
    seeds: int = arg(5, help="seeds 0..N-1 of every task", at_least=1)


@dataclass(frozen=True, kw_only=True)
class FloorCommand(Command):
    """tracking floor: replay demos with a plain PD controller"""

    data: Path = arg(help="dataset directory (from `demos generate`)")
    split: Split = arg("heldout", help="which demos to replay")
    max_episodes_per_task: int = arg(0, help="0 = all", at_least=0)
    csv: Path | None = arg(None, help="write per-episode rows here")
    markdown: Path | None = arg(None, help="write the per-task table here")
    min_episodes_per_task: int = _min_episodes()
    grasp_squeeze: float = _grasp_squeeze()


@dataclass(frozen=True, kw_only=True)
class TrainPolicyCommand(Command):
    """PPO on the tracking env (resumes from --out if a checkpoint exists)"""

    data: Path = arg(help="dataset of demos (references)")
    target: TrainTarget = arg("demo", help="target source the policy sees (predicted: the frozen predictors'; "
                              "demo_reanchored: the demo re-anchored at the judged frame every --refresh-stride "
                              "steps, a perfect predictor)")
    arch: Literal["linktf", "mlp"] = arg("linktf", help="actor-critic: per-link transformer or MLP")
    tasks: str = arg("all", help=_TASKS_HELP)
    out: Path = arg(help="run folder")
    iterations: int = arg(100, help="train until this iteration (a resumed run continues up to it)", at_least=1)
    num_envs: int = arg(32, help="parallel envs", at_least=1)
    horizon: int = arg(32, help="env steps per env per iteration", at_least=1)
    minibatch: int = arg(1024, help="PPO minibatch size, env steps", at_least=1)
    seed: int = arg(0, help="seeds the envs, the policy init and PPO", at_least=0)
    checkpoint_every: int = arg(10, help="iterations between checkpoints", at_least=1)
    no_resume: bool = arg(False, help="start fresh even if --out has a checkpoint")
    wrist_action: Literal["pose", "force"] = arg(
        "pose", help="pose: goal of the impedance wrist drive; force: wrist wrench"
    )
    action_base: Literal["target", "current"] = arg(
        "target", help="what a = 0 means: track the target's next state, or hold still"
    )
    thresholds: Literal["train", "test"] = arg(
        "train", help="failure thresholds that end training episodes: train = test × 1.5, or test"
    )
    first_frame_start: float = arg(
        0.0, help="probability that a training episode starts at frame 0 instead of a random frame",
        at_least=0.0, at_most=1.0,
    )  # fmt: skip
    task_sampling: Literal["uniform", "failure"] = arg(
        "uniform", help="new training episodes: uniform over demos, or tasks weighted by recent failure rate"
    )
    judge_timing: Literal["clock", "aligned"] = arg(
        "clock", help="reward and failure against the demo frame of the same clock time, or the frame the motion "
        "reached (aligned; for a policy whose targets keep their own pace: predicted)")
    pace_reward: float = arg(0.0, help="with --judge-timing aligned: reward per step for the judged frame's advance "
                             "(clipped to 1 frame), which the tracking terms alone do not pay for (0 = off)",
                             at_least=0.0)
    contact_reward: float = arg(0.0, help="weight per hand of the contact-keeping reward term: per fingertip the demo "
                                "has touching its entity, a penalty growing with how much further the simulated tip "
                                "is (the missing-contact rule, made dense; 0 = off)", at_least=0.0)
    contact_rate: float = arg(150.0, help="1/m: the contact term's rate (a tip 1 cm further than the demo's costs "
                              "1 - exp(-rate * 0.01) of its share)", above=0.0)
    task_reward: float = arg(0.0, help="reward per step at the demo's task frames for the task's own completion "
                             "condition holding in the simulation (cut, pour, wipe, shear, stir; 0 = off)",
                             at_least=0.0)
    grasp_squeeze: float = _grasp_squeeze()
    action_l2: float | None = arg(
        None, help="β of the −β‖a‖² action penalty (default: RewardConfig's 0.1); on the residual action it pulls the "
        "policy toward the PD floor wherever the tracking terms do not pay for a correction", at_least=0.0)
    train_contact_margin: float | None = arg(
        None, help="m: in training episodes, a fingertip the demo has touching its entity fails the episode only "
        "when this much further away than the demo's for 3 steps (default: the suite's 0.01; evaluation always "
        "uses it) — a curriculum for targets that put fingertips only roughly where the demo has them")
    epochs: int = arg(5, help="PPO epochs per iteration", at_least=1)
    lr: float = arg(3e-4, help="initial learning rate (KL-adaptive)", above=0.0)
    kl_target: float = arg(0.008, help="approx-KL the learning rate adapts to", above=0.0)
    max_log_std: float | None = arg(
        None, help="ceiling on the policy's log std, kept after every update (fine-tuning with less noise)"
    )
    anchor: float = arg(0.0, help="weight of the PPO loss term coef·KL(π ‖ N(0, σ)) = coef·Σ μ²/2σ²: pulls the action "
                        "mean to 0, which on the residual action is the PD floor (0 = off)", at_least=0.0)
    init_log_std: float | None = arg(
        None, help="initial log std of the Gaussian policy, in action units (default: PolicyConfig's, -2)"
    )
    anneal: tuple[str, ...] = arg(
        (), help="START,END: iterations over which --final-max-log-std and --final-train-contact-margin are reached "
        "(linearly, from the run's initial values)", parse=comma_list)
    final_max_log_std: float | None = arg(
        None, help="with --anneal: the ceiling on the policy's log std at END (it starts at the largest initial "
        "log std or --max-log-std): late iterations explore close to the deterministic policy the test runs")
    final_train_contact_margin: float | None = arg(
        None, help="m, with --anneal: the training missing-contact margin at END (it starts at "
        "--train-contact-margin's), e.g. 0.03 → 0.01", at_least=0.0)
    init_log_std_fingers: float | None = arg(
        None, help="initial log std of the finger-joint action entries (default: --init-log-std's); the suite's "
        "grasps break under far less finger noise than wrist noise")
    critic: Literal["mlp", "token"] = arg(
        "mlp", help="per-link transformer's critic: its own MLP over the observation, or a value head on the "
        "policy token's output (DESIGN §7; shares the trunk)")
    torch_threads: int = arg(0, help="0 = torch default", at_least=0)
    precision: Literal["fp32", "bf16"] = arg(
        "fp32", help="compute precision of the policy's forward/backward in rollouts and updates (bf16: AMX CPUs)")
    retain_memory: bool = arg(False, help="keep freed heap memory for reuse (faster torch steps, more resident memory)")
    predictors: tuple[str, ...] = arg(
        (), help="with --target predicted: comma-separated fold predictors (bundled:NAME or folders)", parse=comma_list)
    predictor_role: Literal["seen", "unseen"] = arg(
        "seen", help="each task's predictor: one that trained on other demos of it, or one that never saw it")
    predictor_inputs: Literal["demo", "live"] = arg(
        "demo", help="what the predictor reads: the recorded demo and its cached features (stage 1) or the frames "
        "rendered from the rollout (stage 2)")
    refresh_stride: int = arg(4, help="control steps between predictor refreshes", at_least=1)
    init_policy: str = arg("", help="start from this policy's weights (bundled:NAME or a folder)")
    backend: Literal["c", "mjwarp"] = arg(
        "c", help="physics engine: MuJoCo C (one model per episode, a thread pool) or MuJoCo Warp (the envs as "
        "worlds of one batched model per task; GPU, or Warp's CPU device; needs dexfuture[warp])")

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.target == "predicted") != bool(self.predictors):
            raise ValueError("--predictors: needed with --target predicted, and only with it")


@dataclass(frozen=True, kw_only=True)
class TrainAverageCommand(Command):
    """one policy from the mean weights of a run's checkpoints (tail averaging)"""

    run: Path = arg(help="training run folder (its checkpoints/iter_N)")
    first: int = arg(help="first iteration averaged", at_least=1)
    last: int = arg(help="last iteration averaged", at_least=1)
    out: Path = arg(help="policy folder to write (replaced atomically)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.last < self.first:
            raise ValueError(f"--last ({self.last}) must be ≥ --first ({self.first})")


@dataclass(frozen=True, kw_only=True)
class TrainPredictorCommand(Command):
    """the future-state predictor on demo windows (resumes from --out if a checkpoint exists)"""

    data: Path = arg(help="dataset of demos with RGB (the feature cache goes to <data>/features)")
    out: Path = arg(help="run folder")
    tasks: str = arg("all", help=_TASKS_HELP)
    split: Split = arg("train", help="demos trained on (the held-out split of the same tasks is logged as val)")
    encoder: str = arg("efficientnet_lite0", help="frozen image encoder (efficientnet_lite0, dinov2_vits14/b14/l14)")
    encoder_weights: Path | None = arg(None, help="local weights of the encoder (DINOv2 needs them; no downloads)")
    no_vision: bool = arg(False, help="ablation: the same model without visual features")
    vision_dropout: float = arg(0.0, help="training: probability that a window's visual terms are dropped",
                                at_least=0.0, at_most=0.9)
    horizons: Literal["h8", "h16", "h24"] = arg("h16", help="horizon schedule: h8 = 0..8, h16 = 0,2..16, h24 = 0,3..24")
    history: int = arg(8, help="K: past frames besides the current one", at_least=0)
    start_frames: int = arg(0, help="with --start-share: windows below this frame are the episode starts", at_least=0)
    start_share: float = arg(0.0, help="share of each batch drawn from the episode starts (0 = uniform)",
                             at_least=0.0, at_most=0.9)
    clock_steps: int = arg(0, help="task clock: the model also reads the control steps since the task began, "
                           "saturating here (0 = none, the paper)", at_least=0)
    train_horizons: int = arg(0, help="horizons computed per training step, drawn each step (0 = all; "
                              "3 of h16's 9 costs about half)", at_least=0)
    closed_loop: str = arg("", help="comma-separated closed-loop window .npz files (DAgger rounds, rolled out "
                           "on --data) to mix into every batch")
    closed_loop_share: float = arg(0.0, help="share of each batch drawn from --closed-loop", at_least=0.0,
                                   at_most=0.9)
    steps: int = arg(2000, help="train until this step (a resumed run continues up to it)", at_least=1)
    batch_size: int = arg(32, help="windows per step (split across torchrun ranks)", at_least=1)
    lr: float = arg(3e-4, help="peak learning rate (warm-up, then cosine)", above=0.0)
    warmup_steps: int = arg(100, help="steps of linear learning-rate warm-up", at_least=1)
    seed: int = arg(0, help="seeds the init and the window sampling", at_least=0)
    checkpoint_every: int = arg(500, help="steps between checkpoints", at_least=1)
    precision: Literal["auto", "fp32", "bf16"] = arg(
        "auto", help="autocast precision (auto: bf16 where the CPU runs it natively, e.g. AMX; else fp32)")
    hidden_dim: int = arg(384, help="transformer width (paper: 384)", at_least=8)
    num_layers: int = arg(4, help="horizon-conditioned blocks", at_least=1)
    torch_threads: int = arg(0, help="0 = torch default", at_least=0)
    no_resume: bool = arg(False, help="start fresh even if --out has a checkpoint")


@dataclass(frozen=True, kw_only=True)
class TrainDaggerCommand(Command):
    """DAgger rounds on a predictor run: roll the hierarchy with its latest predictor on its training demos,
    label the visited states with the demo's future at the time-aligned frame, train on (resumes)"""

    run: Path = arg(help="predictor run folder (dexfuture train predictor --out); rounds go to <run>/closed_loop")
    rounds: int = arg(2, help="bring the run to this many rounds", at_least=1)
    steps_per_round: int = arg(150, help="training steps after each round's rollouts", at_least=1)
    share: float = arg(0.5, help="share of each batch drawn from the closed-loop windows", above=0.0, at_most=0.9)
    driver: str = arg("pd", help="low level following the predicted targets: pd (the PD drives, action 0) or a "
                      "policy spec (bundled:linktf_demo, a run or policy folder)")
    env_from: str = arg("bundled:linktf_demo", help="with --driver pd: policy spec whose env settings the "
                        "rollouts use")
    thresholds: Literal["train", "test"] = arg("test", help="failure thresholds that end a rollout (test: only "
                                               "states from which the task can still pass are labelled)")
    refresh_stride: int = arg(4, help="S: control steps between predictor refreshes", at_least=1)
    max_steps: int = arg(0, help="stop each round's rollouts after this many steps (0 = until all ended)",
                         at_least=0)
    lr: float = arg(0.0, help="peak learning rate of each round's schedule (warm-up, cosine to the run's floor; "
                    "0 = the run's peak)", at_least=0.0)


@dataclass(frozen=True, kw_only=True)
class EvalHorizonsCommand(Command):
    """Table 3: predictors of one fold trained with different horizon schedules, on the tasks they never saw"""

    data: Path = arg(help="test demos with RGB (seeds no predictor trained on)")
    predictors: tuple[str, ...] = arg(
        help="comma-separated SCHEDULE=FOLDER (e.g. h8=runs/a_h8,h16=runs/a,h24=runs/a_h24), same training tasks",
        parse=comma_list)
    stride: int = arg(4, help="frames between evaluated windows", at_least=1)
    out: Path = arg(help="folder for the tables (markdown + CSV)")
    allow_train_seeds: bool = _allow_train_seeds()


@dataclass(frozen=True, kw_only=True)
class ExportPredictorCommand(Command):
    """a predictor folder with bf16 weights (half the size; for shipping)"""

    predictor: Path = arg(help="predictor, checkpoint or run folder (uses latest)")
    out: Path = arg(help="predictor folder to write (replaced atomically)")


@dataclass(frozen=True, kw_only=True)
class EvalPredictorCommand(Command):
    """Table 2: 3-D / UV error and PCK of predictors and baselines per task and horizon"""

    data: Path = arg(help="test demos with RGB (seeds no predictor trained on)")
    predictors: tuple[str, ...] = arg(
        help="comma-separated predictor folders (run folders use latest); several = folds of tasks: each task "
        "is reported by the one that did not train on it (unseen) and by the one that did (seen)",
        parse=comma_list)
    ablations: tuple[str, ...] = arg(
        (), help="comma-separated predictors trained without visual features, same folds", parse=comma_list)
    train_data: Path | None = arg(
        None, help="demos the nearest-neighbour baseline retrieves from (default: the predictors' training data)")
    tasks: str = arg("all", help=_TASKS_HELP)
    stride: int = arg(4, help="frames between evaluated windows", at_least=1)
    out: Path = arg(help="folder for the tables (markdown + CSV) and the figures")
    allow_train_seeds: bool = _allow_train_seeds()

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.predictors:
            raise ValueError("--predictors: give at least one predictor folder")


@dataclass(frozen=True, kw_only=True)
class EvalPolicyCommand(Command):
    """SR, E_t, E_r, E_j, E_ft per task on held-out demos"""

    ckpt: str = arg(help="bundled:NAME, policy folder, checkpoint folder, or run folder (uses latest)")
    data: Path = arg(help="dataset directory of the demos to track")
    target: Target | None = arg(None, help="default: the one it was trained with")
    tasks: str = arg("all", help=_TASKS_HELP)
    split: Split = arg("heldout", help="which demos to evaluate on")
    episodes: int = arg(5, help="episodes per task", at_least=1)
    out: Path | None = arg(None, help="folder for eval.csv (episodes), summary.csv (table) and one mp4 per task")
    no_video: bool = arg(False, help="with --out: write the CSVs only (rendering is slow)")
    min_episodes_per_task: int = _min_episodes()
    allow_train_seeds: bool = _allow_train_seeds()
    backend: Literal["c", "mjwarp"] = arg(
        "c", help="physics engine: MuJoCo C (one model per episode, a thread pool) or MuJoCo Warp (the envs as "
        "worlds of one batched model per task; GPU, or Warp's CPU device; needs dexfuture[warp])")


@dataclass(frozen=True, kw_only=True)
class EvalCompareCommand(Command):
    """PD floor and several policies on the same held-out demos, one table"""

    data: Path = arg(help="dataset directory of the demos to track")
    policies: tuple[str, ...] = arg(
        help="comma-separated: bundled:NAME, policy/checkpoint/run folders", parse=comma_list
    )
    split: Split = arg("heldout", help="which demos to evaluate on")
    episodes: int = arg(5, help="episodes per task", at_least=1)
    out: Path | None = arg(
        None, help="folder for summary.csv (the table's numbers) and each policy's eval.csv and videos"
    )
    markdown: Path | None = arg(None, help="write the comparison table here")
    no_video: bool = arg(False, help="with --out: write the CSVs only")
    min_episodes_per_task: int = _min_episodes()
    allow_train_seeds: bool = _allow_train_seeds()
    floor_grasp_squeeze: float = _grasp_squeeze("the PD floor row's; each policy drives with the one it trained with")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.policies:
            raise ValueError("--policies: give at least one policy (bundled:NAME or a folder)")


@dataclass(frozen=True, kw_only=True)
class EvalTable1Command(Command):
    """Table 1: trackers with demo / no / predicted targets and the hierarchy, all on the same test demos"""

    data: Path = arg(help="test demos (seeds no policy or predictor trained on)")
    predictors: tuple[str, ...] = arg(
        help="comma-separated fold predictors (bundled:NAME or folders): each task's predicted rows use one that "
        "never saw the task (unseen) and, with --roles seen, one that trained on other demos of it", parse=comma_list)
    mlp: str = arg("bundled:mlp_demo", help="the MLP tracker trained with the demo target")
    linktf: str = arg("bundled:linktf_demo", help="the per-link transformer trained with the demo target")
    linktf_none: str = arg("bundled:linktf_none", help="the per-link transformer trained with no target")
    dexfuture: str | None = arg(None, help="the policy trained on predicted targets (the two PPO stages); "
                                "without one the DexFuture rows are left out")  # fmt: skip
    roles: str = arg("unseen,seen", help="predictor roles of the predicted rows: unseen, seen or both")
    split: Split = arg("all", help="which demos of --data")
    episodes: int = arg(24, help="episodes per task", at_least=1)
    refresh_stride: int = arg(4, help="S: control steps between predictor refreshes", at_least=1)
    predictor_inputs: Literal["live", "demo"] = arg(
        "live", help="what the predictor reads: the rollout (the system) or, as a diagnostic, the recorded test "
        "demo (open loop, privileged; --data needs RGB)")
    out: Path = arg(help="folder for table1.md, table1_per_task.md, summary.csv, the episodes' CSVs and the chart")
    video: bool = arg(False, help="also write one mp4 per task and row (slow)")
    timing: Literal["clock", "aligned"] = arg(
        "clock", help="what each state is judged against: the demo frame of the same clock time (the demo's own "
        "phase durations), or the demo frame the motion reached (aligned: a pointer advancing 0-30 frames a step; "
        "1.5x the demo's length to reach its end); the PD floor row is then the PD drives in the env")
    async_predictor: bool = arg(False, help="also each DexFuture row with the predictor in its own thread (the "
                                "policy never waits for it; the target follows the last forecast until the next "
                                "arrives), next to the synchronous row")  # fmt: skip
    forecast_delay: int = arg(0, help="also each DexFuture row with every forecast put in place this many control "
                              "steps after its window (deterministic; the delay benchmarks/control.py measures for "
                              "one robot with the asynchronous predictor)", at_least=0)  # fmt: skip
    min_episodes_per_task: int = _min_episodes()
    allow_train_seeds: bool = _allow_train_seeds()

    def __post_init__(self) -> None:
        super().__post_init__()
        bad = sorted(set(self.roles.split(",")) - {"unseen", "seen"})
        if bad or not self.roles:
            raise ValueError(f"--roles: expected unseen, seen or unseen,seen, got {self.roles!r}")


@dataclass(frozen=True, kw_only=True)
class EvalStridesCommand(Command):
    """refresh-stride ablation: SR and evaluation speed of predicted targets refreshed every S steps"""

    data: Path = arg(help="test demos (seeds no policy or predictor trained on)")
    predictors: tuple[str, ...] = arg(help="comma-separated fold predictors (bundled:NAME or folders)",
                                      parse=comma_list)
    policy: str = arg("bundled:linktf_demo", help="the policy that follows the predicted targets")
    role: Literal["unseen", "seen"] = arg("unseen", help="each task's predictor: never saw it, or trained on it")
    strides: tuple[str, ...] = arg(("1", "2", "4", "8", "16"), help="comma-separated S values", parse=comma_list)
    split: Split = arg("all", help="which demos of --data")
    episodes: int = arg(24, help="episodes per task", at_least=1)
    out: Path = arg(help="folder for strides.md, summary.csv and episodes.csv")
    min_episodes_per_task: int = _min_episodes()
    allow_train_seeds: bool = _allow_train_seeds()

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.strides or not all(s.isdigit() and int(s) >= 1 for s in self.strides):
            raise ValueError(f"--strides: expected comma-separated integers ≥ 1, got {','.join(self.strides)!r}")


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in comma_list(text))


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in comma_list(text))


@dataclass(frozen=True, kw_only=True)
class RecordTransitionsCommand(Command):
    """rollouts of demos with their actions (the world model's training data), in the dataset format"""

    data: Path = arg(help="demos to roll out (training seeds)")
    out: Path = arg(help="dataset to write (fields action and action_valid beside the state)")
    tasks: str = arg("all", help=_TASKS_HELP)
    split: Split = arg("all", help="which demos of --data")
    driver: str = arg("floor", help="'floor' (the PD floor's command plus noise, in the planner's action space) or a "
                      "policy folder / bundled:NAME (its sampled actions, converted to the planner's space)")
    noise_levels: tuple[float, ...] = arg((0.0, 0.05, 0.15, 0.3), parse=_floats,
                                          help="with the floor: comma-separated action-noise std, one per rollout, "
                                          "cycled")  # fmt: skip
    noise_rho: float = arg(0.9, help="AR(1) correlation of the noise between control steps", at_least=0.0,
                           at_most=0.99)
    rollouts_per_demo: int = arg(2, help="rollouts of every demo", at_least=1)
    num_envs: int = arg(8, help="rollouts simulated at once", at_least=1)
    seed: int = arg(0, help="seeds the noise", at_least=0)
    overwrite: bool = arg(False, help="replace --out if it exists")


@dataclass(frozen=True, kw_only=True)
class TrainWorldModelCommand(Command):
    """the DexWM-style action-conditioned world model on recorded transitions (resumes from --out)"""

    data: tuple[str, ...] = arg(help="comma-separated recorded-transition datasets", parse=comma_list)
    out: Path = arg(help="run folder")
    tasks: str = arg("all", help=_TASKS_HELP)
    init: str | None = arg(None, help="fine-tune this world model (a run folder, checkpoint or world_model/ folder)")
    steps: int = arg(1500, help="train until this step (a resumed run continues up to it)", at_least=1)
    batch_size: int = arg(128, help="windows per step", at_least=1)
    unroll: int = arg(4, help="steps the loss unrolls the model (fed its own predictions)", at_least=1)
    lr: float = arg(1e-3, help="peak learning rate (warm-up, then cosine)", above=0.0)
    warmup_steps: int = arg(100, help="steps of linear learning-rate warm-up", at_least=1)
    val_fraction: float = arg(0.1, help="share of each task's source demos whose rollouts are held out",
                              at_least=0.0, at_most=0.5)
    checkpoint_every: int = arg(250, help="steps between checkpoints", at_least=1)
    seed: int = arg(0, help="seeds the init and the window sampling", at_least=0)
    hidden_dim: int = arg(64, help="token width", at_least=8)
    num_layers: int = arg(2, help="AdaLN-Zero blocks", at_least=1)
    num_heads: int = arg(4, help="attention heads", at_least=1)
    torch_threads: int = arg(0, help="0 = torch default", at_least=0)
    no_resume: bool = arg(False, help="start fresh even if --out has a checkpoint")


@dataclass(frozen=True, kw_only=True)
class EvalTable4Command(Command):
    """Table 4: DexWM-style CEM planning (world model / simulator) against DexFuture, speed and SR in one run"""

    data: Path = arg(help="test demos (seeds no world model, policy or predictor trained on)")
    tasks: str = arg("cut_bread,pour_mug", help=_TASKS_HELP)
    world_model: str = arg(help="world model trained on the other tasks only (the No-finetune rows)")
    world_model_finetuned: str | None = arg(None, help="that world model fine-tuned on the evaluated tasks (the "
                                            "Finetune rows; left out without one)")  # fmt: skip
    goal_horizons: tuple[int, ...] = arg((1, 16), parse=_ints, help="comma-separated goal horizons of the DexWM rows")
    simulator_horizons: tuple[int, ...] = arg((1,), parse=_ints, help="goal horizons of the simulator-model CEM rows "
                                              "(empty: none)")  # fmt: skip
    budget: Literal["paper", "dexwm"] = arg("paper", help="CEM budget: the paper's state-based one (horizon 16, "
                                            "128 samples, 16 elites, 4 iterations) or DexWM's original (3, 1024, "
                                            "10, 10)")  # fmt: skip
    cem_samples: int | None = arg(None, help="override the budget's samples per iteration (elites scale with it)",
                                  at_least=2)
    cem_iterations: int | None = arg(None, help="override the budget's CEM iterations", at_least=1)
    goal_prior_std: float | None = arg(None, help="also rows (beyond the paper) whose CEM starts from the command "
                                       "towards the goal instead of holding still, with this initial std (the "
                                       "first goal horizon's DexWM row and each simulator row)", above=0.0)
    policy: str = arg("bundled:linktf_demo", help="the low level of the DexFuture row (and the oracle row)")
    predictors: tuple[str, ...] = arg(("bundled:foldA", "bundled:foldB"), parse=comma_list,
                                      help="fold predictors of the DexFuture row (each task's never saw it)")
    refresh_stride: int = arg(4, help="S of the DexFuture row", at_least=1)
    split: Split = arg("all", help="which demos of --data")
    episodes: int = arg(3, help="episodes per task (every row the same demos)", at_least=1)
    speed_steps: int = arg(8, help="control steps each row's one-env speed is measured over", at_least=1)
    num_envs: int = arg(8, help="episodes simulated at once", at_least=1)
    seed: int = arg(0, help="seeds the CEM samples", at_least=0)
    out: Path = arg(help="folder for table4.md, summary.csv, episodes.csv")
    min_episodes_per_task: int = _min_episodes()
    allow_train_seeds: bool = _allow_train_seeds()


@dataclass(frozen=True, kw_only=True)
class RunCommand(Command):
    """main job: demos of every task, contact sheet, video, tracking floor, Table 1 of the bundled models"""

    out: Path = arg(Path("runs/main"), help="output directory")
    per_task: int = arg(2, help="demos per task", at_least=1)
    image_size: int = arg(224, help="egocentric camera width = height, px", at_least=32, at_most=1024)
    eval_per_task: int = arg(
        2, help="fresh demos per task Table 1 evaluates the bundled policies and predictors on (0 = skip)", at_least=0
    )
