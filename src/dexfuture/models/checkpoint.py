"""Policy checkpoints: a folder that describes itself, loads alone, or fails with one clear line.

    policy/
      config.json         the PolicyConfig, every field (+ its schema_version)
      model.safetensors   weights and observation-normaliser statistics
      tracking.json       how the policy acts and how it got there: format and layout versions, the
                          target source, the fully resolved EnvConfig (reward and scene included), the PPO
                          hyper-parameters, training progress (iteration, env steps, seed, data, split,
                          tasks, git commit, the demo seeds trained on) and the sha256 of model.safetensors

Why every EnvConfig field and not just the overrides: a policy acts *through* the env's action decoding
(EMA weight, residual scales, wrist drive, thresholds). A folder that stored only the overrides changed
how a shipped policy behaves whenever a default changed; this one rebuilds the exact config it trained
with. A field the file lacks (code newer than the checkpoint) takes today's default and is listed in
:attr:`PolicyCheckpoint.defaulted`; a field the code does not know is an error.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import logging
import types
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dexfuture.atomic import atomic_dir, file_sha256, write_text_atomic
from dexfuture.models.policy.base import ActorCritic, PolicyConfig, make_policy
from dexfuture.sim.env import EnvConfig
from dexfuture.sim.env.config import SAME_AS_BEFORE_DEFAULTS
from dexfuture.spec.layout import LAYOUT_VERSIONS
from dexfuture.spec.target_layout import NO_REFERENCE_TARGET, NO_REFERENCE_TARGETS

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TRACKING_FILE = "tracking.json"
POLICY_FILES = (CONFIG_FILE, WEIGHTS_FILE, TRACKING_FILE)
POLICY_SCHEMA_VERSION = 3  # config.json: the PolicyConfig fields; 2 added `critic`, 3 `init_log_std_fingers`
#: config.json versions still read → what the fields they predate meant in them (from the file's own fields)
POLICY_SCHEMA_COMPAT = {
    # before version 2 the per-link transformer's value head sat on its trunk; the MLP's critic was its own MLP
    1: lambda data: {"critic": "token" if data.get("arch", "linktf") == "linktf" else "mlp",
                     "init_log_std_fingers": None},
    2: lambda data: {"init_log_std_fingers": None},  # one initial log std for every action entry
}
#: tracking.json format: 1 = target + EnvConfig *overrides* only (before this module); 2 = fully resolved
FORMAT_VERSION = 2
#: tracking.json's own keys; every other key is training progress (``PolicyCheckpoint.meta``)
TRACKING_KEYS = frozenset({"format_version", "layout_versions", "target", "env", "ppo", "weights_sha256",
                           "no_reference_target"})  # fmt: skip
#: meta key: ``{task: sorted demo seeds}`` the policy trained on (over every resume); absent = not recorded
TRAIN_SEEDS_KEY = "train_seeds"


@dataclass
class PolicyCheckpoint:
    """What a policy folder holds. ``env_config`` is the config to run the policy in (evaluators override
    only what evaluation changes: env count, random starts, thresholds; None for a policy trained on
    another :class:`~dexfuture.spec.vec_env.VecEnv` than the tracking env); ``ppo`` is None where it was not
    recorded; ``meta`` is the training progress (iteration, env_steps, seed, data, tasks, git_commit, ...)."""

    policy: ActorCritic
    env_config: EnvConfig | None
    target: str
    ppo: dict | None
    meta: dict
    path: Path
    defaulted: tuple[str, ...] = field(default=())  # EnvConfig fields absent from the file (today's defaults)
    #: ``{task: demo seeds}`` it trained on (``meta["train_seeds"]``); None where not recorded (bundled
    #: policies, checkpoints from before it was, a run on another VecEnv): evaluations cannot check them
    train_seeds: dict[str, frozenset[int]] | None = None


def train_seeds_record(pairs: Iterable[tuple[str, int]]) -> dict[str, list[int]]:
    """``(task, seed)`` pairs → the ``train_seeds`` meta entry: ``{task: sorted unique seeds}``, tasks sorted."""
    seeds: dict[str, set[int]] = {}
    for task, seed in pairs:
        seeds.setdefault(str(task), set()).add(int(seed))
    return {task: sorted(values) for task, values in sorted(seeds.items())}


def _parse_train_seeds(path: Path, value: Any) -> dict[str, frozenset[int]] | None:
    if value is None:
        return None
    ok = isinstance(value, dict) and all(
        isinstance(v, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in v) for v in value.values()
    )
    if not ok:
        raise ValueError(f"{path}: {TRAIN_SEEDS_KEY!r} must map task names to lists of integer seeds")
    return {task: frozenset(v) for task, v in value.items()}


# ---- dataclass ⇄ JSON ---------------------------------------------------------------------------


def config_to_json(config: Any, *, where: str = "config") -> Any:
    """A (nested) config dataclass as JSON-ready values: dataclasses → objects, tuples → lists."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: config_to_json(getattr(config, f.name), where=f"{where}.{f.name}")
                for f in dataclasses.fields(config)}  # fmt: skip
    if isinstance(config, (list, tuple)):
        return [config_to_json(v, where=f"{where}[{i}]") for i, v in enumerate(config)]
    if isinstance(config, dict):
        if not all(isinstance(k, str) for k in config):
            raise ValueError(f"{where}: dict keys must be strings to be saved as JSON")
        return {k: config_to_json(v, where=f"{where}.{k}") for k, v in config.items()}
    if config is None or isinstance(config, (bool, int, float, str)):
        return config
    if hasattr(config, "item") and getattr(config, "ndim", None) == 0:  # numpy / torch scalar
        return config.item()
    raise ValueError(f"{where}: a {type(config).__name__} cannot be saved as JSON")


def config_from_json(cls: type, data: Any, *, where: str) -> tuple[Any, list[str]]:
    """Rebuild a config dataclass ``cls`` from :func:`config_to_json`'s output, guided by its type hints
    (so tuples come back as tuples, nested dataclasses as dataclasses). → (config, fields that were
    absent and took their default, as dotted names). Raises ValueError naming ``where`` and the field."""
    defaulted: list[str] = []
    return _decode(cls, data, where, defaulted), defaulted


def _decode(hint: Any, value: Any, where: str, defaulted: list[str]) -> Any:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _decode_dataclass(hint, value, where, defaulted)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
        return _decode(hint, value, where, defaulted)
    if hint is tuple or origin is tuple:
        if not isinstance(value, list):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if not args:  # bare ``tuple``: nested lists become tuples too
            return tuple(_decode(tuple, v, where, defaulted) if isinstance(v, list) else v for v in value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, f"{where}[{i}]", defaulted) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{where}: expected a list of {len(args)}, got {value!r}")
        return tuple(_decode(a, v, f"{where}[{i}]", defaulted) for i, (a, v) in enumerate(zip(args, value)))
    if hint is list or origin is list:
        if not isinstance(value, list):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return [_decode(args[0], v, f"{where}[{i}]", defaulted) for i, v in enumerate(value)] if args else value
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object, got {value!r}")
        return {k: _decode(args[1], v, f"{where}.{k}", defaulted) for k, v in value.items()} if args else value
    return value  # str, int, float, bool, Any: JSON keeps them as they were written


def _decode_dataclass(cls: type, value: Any, where: str, defaulted: list[str]) -> Any:
    if not isinstance(value, dict):
        raise ValueError(f"{where}: expected an object with the fields of {cls.__name__}, got {value!r}")
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in value:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"{where} has field {name!r} that this code's {cls.__name__} does not know{hint}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, f in known.items():
        if name in value:
            kwargs[name] = _decode(hints[name], value[name], f"{where}.{name}", defaulted)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ValueError(f"{where} lacks the required field {name!r} of {cls.__name__}")
        else:
            defaulted.append(f"{where}.{name}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


def _checked_json(config: Any, *, where: str) -> Any:
    """:func:`config_to_json`, refusing a config that would not come back equal from the file."""
    data = json.loads(json.dumps(config_to_json(config, where=where)))
    again, _ = config_from_json(type(config), data, where=where)
    differs = _first_difference(config, again, where)
    if differs:
        raise ValueError(f"{differs}: does not survive a JSON round trip (its value is not of the type its hint says)")
    return data


def _first_difference(a: Any, b: Any, where: str) -> str | None:
    if dataclasses.is_dataclass(a) and type(a) is type(b):
        for f in dataclasses.fields(a):
            if found := _first_difference(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}"):
                return found
        return None
    return where if type(a) is not type(b) or a != b else None


# ---- files ------------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (a policy folder holds {', '.join(POLICY_FILES)})")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text (truncated or corrupt file)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno}; "
                         "truncated or corrupt file)") from None  # fmt: skip
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _dumps(data: dict) -> str:
    return json.dumps(data, indent=1)


def write_policy(
    folder: str | Path,
    policy: ActorCritic,
    *,
    env_config: EnvConfig | None,
    target: str,
    ppo: dict | None = None,
    meta: dict | None = None,
) -> Path:
    """Write the three files into ``folder`` (created; not atomic by itself: for a folder that is part of a
    bigger atomic write, like the runner's ``iter_N``; otherwise use :func:`save_policy`)."""
    folder = Path(folder)
    if env_config is not None and not isinstance(env_config, EnvConfig):
        raise TypeError(f"env_config must be an EnvConfig or None, got {type(env_config).__name__}")
    if meta and TRACKING_KEYS & set(meta):
        raise ValueError(f"meta may not use the keys {sorted(TRACKING_KEYS & set(meta))} (tracking.json's own)")
    config = {**_checked_json(policy.config, where="policy config"), "schema_version": POLICY_SCHEMA_VERSION}
    env = None if env_config is None else _checked_json(env_config, where="env config")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CONFIG_FILE).write_text(_dumps(config))
    weights = folder / WEIGHTS_FILE
    save_file({k: v.detach().contiguous() for k, v in policy.state_dict().items()}, str(weights))
    tracking = {"format_version": FORMAT_VERSION, "layout_versions": dict(LAYOUT_VERSIONS), "target": target,
                "no_reference_target": NO_REFERENCE_TARGET, "env": env, "ppo": config_to_json(ppo, where="ppo"),
                **config_to_json(meta or {}, where="meta"), "weights_sha256": file_sha256(weights)}  # fmt: skip
    (folder / TRACKING_FILE).write_text(_dumps(tracking))
    return folder


def save_policy(
    directory: str | Path,
    policy: ActorCritic,
    *,
    env_config: EnvConfig | None,
    target: str,
    ppo: dict | None = None,
    meta: dict | None = None,
) -> Path:
    """Atomically write (or replace) the policy folder ``directory``: a reader sees the old folder or the
    complete new one. ``ppo``: the PPO hyper-parameters as a plain dict; ``meta``: training progress."""
    directory = Path(directory)
    with atomic_dir(directory) as tmp:
        write_policy(tmp, policy, env_config=env_config, target=target, ppo=ppo, meta=meta)
    return directory


def _check_versions(path: Path, tracking: dict) -> None:
    version = tracking.get("format_version", 1)
    if version == 1:
        raise ValueError(f"{path}: format 1 (EnvConfig overrides only), this code reads format {FORMAT_VERSION}; "
                         "convert it once with dexfuture.models.checkpoint.upgrade_format1")  # fmt: skip
    if version != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {version!r} is not supported (expected {FORMAT_VERSION})")
    saved = tracking.get("layout_versions")
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: no layout_versions object (expected {LAYOUT_VERSIONS})")
    for name in sorted(set(saved) | set(LAYOUT_VERSIONS)):
        if saved.get(name) != LAYOUT_VERSIONS.get(name):
            raise ValueError(f"{path}: policy was saved with {name} layout {saved.get(name)}, "
                             f"this code reads layout {LAYOUT_VERSIONS.get(name)}")  # fmt: skip


def _read_policy_config(path: Path) -> PolicyConfig:
    data = _read_json(path)
    version = data.pop("schema_version", None)
    if version != POLICY_SCHEMA_VERSION and version not in POLICY_SCHEMA_COMPAT:
        readable = ", ".join(str(v) for v in sorted({POLICY_SCHEMA_VERSION, *POLICY_SCHEMA_COMPAT}))
        raise ValueError(f"{path}: schema_version {version} is not supported (expected one of {readable})")
    if version in POLICY_SCHEMA_COMPAT:
        data = {**POLICY_SCHEMA_COMPAT[version](data), **data}
    try:
        config, missing = config_from_json(PolicyConfig, data, where="policy config")
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    if missing:
        log.warning("%s: %s absent, today's defaults used", path, ", ".join(missing))
    return config


def _make(config_path: Path) -> ActorCritic:
    try:
        return make_policy(_read_policy_config(config_path))
    except (KeyError, ValueError) as e:  # unknown arch, or a value the arch refuses
        raise ValueError(f"{config_path}: {e.args[0]}") from None


def _load_weights(path: Path, policy: ActorCritic, expected_sha256: str | None) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (a policy folder holds {', '.join(POLICY_FILES)})")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{path}: not a readable safetensors file ({e}; truncated or corrupt file)") from None
    if expected_sha256 is not None and file_sha256(path) != expected_sha256:
        raise ValueError(f"{path}: sha256 differs from the one in {TRACKING_FILE} (corrupt or replaced weights)")
    want = policy.state_dict()
    missing, unexpected = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    shapes = [k for k in sorted(set(want) & set(state)) if tuple(want[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or shapes:
        found = (("missing", missing), ("unexpected", unexpected), ("wrong shape", shapes))
        detail = "; ".join(f"{what} {names[:3]}" for what, names in found if names)
        raise ValueError(f"{path}: weights do not match arch {policy.config.arch!r} of {CONFIG_FILE} ({detail})")
    policy.load_state_dict(state)


def load_checkpoint(directory: str | Path) -> PolicyCheckpoint:
    """Everything a policy folder holds, checked: layout versions, configs, weights against the arch."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such policy folder (expected {', '.join(POLICY_FILES)})")
    tracking_path = directory / TRACKING_FILE
    tracking = _read_json(tracking_path)
    _check_versions(tracking_path, tracking)
    for key, kind in (("target", str), ("env", (dict, type(None))), ("weights_sha256", str)):
        if key not in tracking or not isinstance(tracking[key], kind):
            raise ValueError(f"{tracking_path}: {key!r} missing or of the wrong type")
    env_config, defaulted = None, []
    if tracking["env"] is not None:
        try:
            env_config, defaulted = config_from_json(EnvConfig, tracking["env"], where="env")
            defaulted = [d for d in defaulted if d.split(".")[-1] not in SAME_AS_BEFORE_DEFAULTS]
        except ValueError as e:
            raise ValueError(f"{tracking_path}: {e}") from None
    if defaulted:
        log.warning("%s: %s absent (saved by older code), today's defaults used", tracking_path, ", ".join(defaulted))
    policy = _make(directory / CONFIG_FILE)
    _load_weights(directory / WEIGHTS_FILE, policy, tracking["weights_sha256"])
    _match_no_reference_target(tracking_path, tracking, policy)
    meta = {k: v for k, v in tracking.items() if k not in TRACKING_KEYS}
    train_seeds = _parse_train_seeds(tracking_path, meta.get(TRAIN_SEEDS_KEY))
    return PolicyCheckpoint(policy=policy, env_config=env_config, target=tracking["target"], ppo=tracking.get("ppo"),
                            meta=meta, path=directory, defaulted=tuple(defaulted), train_seeds=train_seeds)  # fmt: skip


def _match_no_reference_target(path: Path, tracking: dict, policy: ActorCritic) -> None:
    """Make a policy trained on an older no-target observation act as it was trained.

    ``no_reference_target`` records what the target held when the source gave no reference
    (:data:`~dexfuture.spec.target_layout.NO_REFERENCE_TARGET`); a file without it is from before it was
    recorded, when that was the all-zero target. A ``none`` policy of that time only ever saw zeros there
    (its target normaliser's running mean is exactly 0), so its normalised target was exactly 0. Today's
    env shows it the current state instead: an infinite variance of its target normaliser maps every
    target back to exactly 0, so it acts bit for bit as before (and stays blind to the target if trained on).
    """
    value = tracking.get("no_reference_target", "zeros")
    if value not in NO_REFERENCE_TARGETS:
        raise ValueError(f"{path}: no_reference_target {value!r} is not one of {NO_REFERENCE_TARGETS}")
    if value != "zeros" or tracking["target"] != "none":
        return
    norm = policy.norms["target"]
    if bool(norm.mean.any()):
        raise ValueError(f"{path}: a 'none' policy from before no_reference_target was recorded, but its "
                         "target normaliser's mean is not 0 (it did not see an all-zero target)")  # fmt: skip
    norm.var.fill_(float("inf"))
    log.info("%s: trained on the all-zero no-target observation; its target input is ignored", path)


def load_policy(directory: str | Path) -> ActorCritic:
    """The policy of a policy folder (all checks of :func:`load_checkpoint`)."""
    return load_checkpoint(directory).policy


def upgrade_format1(directory: str | Path, *, resolved: dict | None = None, note: str = "") -> dict:
    """Rewrite a format-1 ``tracking.json`` (target + EnvConfig overrides) as format 2, in place; the
    weights and ``config.json`` stay byte for byte. The env config becomes ``EnvConfig(**resolved,
    **overrides)`` with *today's* defaults for the rest: run it once, before a default changes.
    ``resolved``: fields format 1 did not record (the runner set ``num_envs``, ``random_start`` and
    ``seed`` itself). → the new tracking dict."""
    directory = Path(directory)
    path = directory / TRACKING_FILE
    old = _read_json(path)
    if old.get("format_version", 1) != 1:
        raise ValueError(f"{path}: already format {old['format_version']}")
    _load_weights(directory / WEIGHTS_FILE, _make(directory / CONFIG_FILE), None)
    fields = {**(resolved or {}), **old.get("env", {})}
    try:
        env, _ = config_from_json(EnvConfig, fields, where="env")
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    meta = {k: v for k, v in old.items() if k not in ("target", "env")}
    if note:
        meta["note"] = note
    tracking = {"format_version": FORMAT_VERSION, "layout_versions": dict(LAYOUT_VERSIONS), "target": old["target"],
                "env": _checked_json(env, where="env config"), "ppo": old.get("ppo"), **meta,
                "weights_sha256": file_sha256(directory / WEIGHTS_FILE)}  # fmt: skip
    write_text_atomic(path, _dumps(tracking))
    return tracking


def resolve_policy_dir(path: str) -> Path:
    """A policy folder (``config.json`` + ``model.safetensors``) from: ``bundled:NAME`` (shipped with the
    package), a policy folder, a checkpoint folder, or a run folder (its latest checkpoint)."""
    if path.startswith("bundled:"):
        from dexfuture.assets import bundled_policy

        return bundled_policy(path.split(":", 1)[1])
    p = Path(path)
    files = ("config.json", "model.safetensors")  # a run folder has a config.json too: its training config
    if not all((p / name).is_file() for name in files):
        if (p / "policy").is_dir():  # a checkpoint folder
            p = p / "policy"
        elif (p / "latest").is_file():  # a run folder
            p = p / (p / "latest").read_text().strip() / "policy"
    missing = [name for name in files if not (p / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{path}: not a policy, checkpoint or run folder (no {' / '.join(missing)}"
            + (f" in {p})" if p != Path(path) else ")")
        )
    return p
