"""Policy checkpoints: save → load round trip, one clear line per broken file, the fully resolved env
config of bundled policies surviving a changed default, and the runner's clean-up after a crash."""

import dataclasses
import inspect
import json
import shutil

import numpy as np
import pytest
import torch

from dexfuture.assets import bundled_policy
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.demos.generate import iter_demos
from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.data.tasks import registered_tasks
from dexfuture.models.checkpoint import (
    FORMAT_VERSION,
    config_from_json,
    config_to_json,
    load_checkpoint,
    load_policy,
    save_policy,
    upgrade_format1,
)
from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.sim.camera import Camera
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.env import EnvConfig, TrackingEnv, load_episodes
from dexfuture.sim.reward import RewardConfig
from dexfuture.sim.scene import SceneConfig
from dexfuture.spec.layout import LAYOUT_VERSIONS, OBS_DIMS, OBS_LAYOUT_VERSION
from dexfuture.train.ppo.algorithm import PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig


@pytest.fixture(scope="module")
def cut_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cut") / "demos"
    with DatasetWriter(out, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=["cut_bread"]) as w:
        for frames, episode, meta, _ in iter_demos(["cut_bread"], 1, seed=0, render=False):
            w.add_episode(frames, episode, meta)
    return out


def _odd_env_config() -> EnvConfig:
    """Every nested kind changed from its default: tuples, a dict of tuples, a frozen dataclass, a dict."""
    tips = {**RewardConfig().tips, "thumb": (0.7, 99.0)}
    camera = Camera(pos=(0.1, -0.5, 0.6), look_at=(0.0, 0.0, 0.1), width=64, height=48)
    return EnvConfig(num_envs=3, ema=0.45, wrist_action="force", seed=7,
                     reward=RewardConfig(wrist_pos=(0.2, 30.0), tips=tips),
                     scene=SceneConfig(camera=camera, physics_substeps=6, extra={"note": [1, 2]}))  # fmt: skip


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="mlp", mlp_hidden=(32, 16), value_hidden=(16,)))
    policy.update_normalizers({k: torch.randn(9, d) * 2 + 1 for k, d in OBS_DIMS.items()})
    meta = {"iteration": 3, "env_steps": 96, "seed": 7, "data": "/d", "tasks": ["cut_bread"], "git_commit": "abc"}
    path = save_policy(tmp_path / "p", policy, env_config=_odd_env_config(), target="none",
                       ppo=dataclasses.asdict(PPOHyperParams(epochs=2)), meta=meta)  # fmt: skip
    return policy, path


def _edit_json(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_round_trip_equal_outputs_and_configs(saved):
    policy, path = saved
    ckpt = load_checkpoint(path)
    assert ckpt.policy.config == policy.config and isinstance(ckpt.policy.config.mlp_hidden, tuple)
    assert ckpt.env_config == _odd_env_config()
    assert config_to_json(ckpt.env_config) == config_to_json(_odd_env_config())  # scene.extra too (compare=False)
    assert isinstance(ckpt.env_config.reward.tips["thumb"], tuple) and isinstance(ckpt.env_config.scene.camera, Camera)
    assert ckpt.target == "none" and ckpt.ppo == dataclasses.asdict(PPOHyperParams(epochs=2))
    assert ckpt.meta["iteration"] == 3 and ckpt.meta["tasks"] == ["cut_bread"] and ckpt.defaulted == ()
    obs = {k: torch.randn(5, d) * 3 for k, d in OBS_DIMS.items()}
    for a, b in zip(policy(obs), ckpt.policy(obs)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for k in policy.norms:
        assert torch.equal(policy.norms[k].var, ckpt.policy.norms[k].var)
    tracking = json.loads((path / "tracking.json").read_text())
    assert tracking["format_version"] == FORMAT_VERSION and tracking["layout_versions"] == LAYOUT_VERSIONS
    save_policy(path, ckpt.policy, env_config=ckpt.env_config, target="demo")  # replaces the folder
    assert load_checkpoint(path).target == "demo" and not list(path.parent.glob(".p.*"))


def test_config_json_round_trip_refuses_what_it_cannot_rebuild(tmp_path):
    cfg, missing = config_from_json(RewardConfig, config_to_json(RewardConfig()), where="r")
    assert cfg == RewardConfig() and missing == []
    policy = make_policy(PolicyConfig(arch="mlp"))
    with pytest.raises(ValueError, match=r"env config\.scene\.extra\.x: a set cannot be saved as JSON"):
        save_policy(tmp_path / "p", policy, env_config=EnvConfig(scene=SceneConfig(extra={"x": {1}})), target="demo")
    with pytest.raises(ValueError, match=r"env config\.lookahead: does not survive a JSON round trip"):
        save_policy(tmp_path / "p", policy, env_config=EnvConfig(lookahead=(1, 2)), target="demo")
    assert not list(tmp_path.iterdir())  # nothing written


def test_policy_of_another_env_has_no_env_config(tmp_path):
    """A runner given a VecEnv that is not the tracking env records no env config rather than a made-up one."""
    policy = make_policy(PolicyConfig(arch="mlp", mlp_hidden=(8,), value_hidden=(8,)))
    ckpt = load_checkpoint(save_policy(tmp_path / "p", policy, env_config=None, target="demo", meta={"iteration": 1}))
    assert ckpt.env_config is None and ckpt.meta == {"iteration": 1} and ckpt.ppo is None
    with pytest.raises(ValueError, match=r"meta may not use the keys \['env'\]"):
        save_policy(tmp_path / "q", policy, env_config=None, target="demo", meta={"env": {}})


@pytest.mark.parametrize("name", ["config.json", "model.safetensors", "tracking.json"])
def test_missing_file(saved, name):
    _, path = saved
    (path / name).unlink()
    with pytest.raises(FileNotFoundError, match=rf"p/{name}: missing \(a policy folder holds config.json, "):
        load_checkpoint(path)


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing: no such policy folder"):
        load_policy(tmp_path / "nothing")


@pytest.mark.parametrize("name", ["config.json", "tracking.json"])
def test_truncated_json(saved, name):
    _, path = saved
    text = (path / name).read_text()
    (path / name).write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=rf"{name}: not valid JSON \(.* at line \d+ column \d+; truncated or corrupt"):
        load_checkpoint(path)
    (path / name).write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match=rf"{name}: not UTF-8 text"):
        load_checkpoint(path)
    (path / name).write_text("[1, 2]")
    with pytest.raises(ValueError, match=rf"{name}: expected a JSON object, got list"):
        load_checkpoint(path)


def test_truncated_or_corrupt_weights(saved):
    _, path = saved
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(
        ValueError, match=r"model.safetensors: not a readable safetensors file \(.*truncated or corrupt"
    ):
        load_checkpoint(path)
    flipped = bytearray(data)
    flipped[-5] ^= 0xFF  # inside a tensor: the header still parses
    weights.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match=r"model.safetensors: sha256 differs from the one in tracking.json"):
        load_checkpoint(path)


def test_weights_not_matching_the_arch(saved):
    _, path = saved
    _edit_json(path / "config.json", lambda c: c.update(mlp_hidden=[32, 8]))
    with pytest.raises(
        ValueError, match=r"model.safetensors: weights do not match arch 'mlp' of config.json \(.*wrong"
    ):
        load_checkpoint(path)
    _edit_json(path / "config.json", lambda c: c.update(arch="linktf"))
    with pytest.raises(ValueError, match=r"weights do not match arch 'linktf' of config.json \(missing \["):
        load_checkpoint(path)
    _edit_json(path / "config.json", lambda c: c.update(arch="gru"))
    with pytest.raises(ValueError, match=r"config.json: unknown policy arch 'gru'"):
        load_checkpoint(path)


def test_linktf_critic_of_version1_folders_and_bad_critic(tmp_path):
    """A config.json of schema version 1 predates ``PolicyConfig.critic``: its per-link transformer had the
    value head on the trunk ("token"), and it loads as such (outputs unchanged); an unknown critic is one line."""
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="linktf", critic="token", num_layers=1, ff_dim=32, value_hidden=(16,)))
    path = save_policy(tmp_path / "p", policy, env_config=None, target="demo")
    assert json.loads((path / "config.json").read_text())["critic"] == "token"

    def as_version1(c):
        del c["critic"]
        c["schema_version"] = 1

    _edit_json(path / "config.json", as_version1)
    loaded = load_checkpoint(path).policy
    assert loaded.config.critic == "token"
    obs = {k: torch.randn(3, d) for k, d in OBS_DIMS.items()}
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(policy(obs), loaded(obs)))
    _edit_json(path / "config.json", lambda c: c.update(schema_version=2, critic="gru"))
    with pytest.raises(ValueError, match=r"config.json: PolicyConfig.critic 'gru': expected one of mlp, token$"):
        load_checkpoint(path)


def test_layout_version_mismatch(saved):
    _, path = saved
    _edit_json(path / "tracking.json", lambda t: t["layout_versions"].update(observation=0))
    want = f"policy was saved with observation layout 0, this code reads layout {OBS_LAYOUT_VERSION}"
    with pytest.raises(ValueError, match=rf"tracking.json: {want}"):
        load_checkpoint(path)
    _edit_json(path / "tracking.json", lambda t: t.pop("layout_versions"))
    with pytest.raises(ValueError, match=r"tracking.json: no layout_versions object"):
        load_checkpoint(path)


def test_unknown_env_field_and_older_formats(saved):
    _, path = saved
    tracking = path / "tracking.json"
    original = tracking.read_text()
    _edit_json(tracking, lambda t: t["env"].update(emaa=0.5))
    with pytest.raises(ValueError, match=r"tracking.json: env has field 'emaa' that this code's EnvConfig does not "
                                         r"know \(did you mean 'ema'\?\)"):  # fmt: skip
        load_checkpoint(path)
    tracking.write_text(original)
    _edit_json(tracking, lambda t: t["env"]["reward"].update(bogus=[1, 2]))
    with pytest.raises(ValueError, match=r"env.reward has field 'bogus' that this code's RewardConfig does not know"):
        load_checkpoint(path)
    tracking.write_text(original)
    _edit_json(tracking, lambda t: t["env"].update(wrist_action="joint"))
    with pytest.raises(ValueError, match=r"tracking.json: env: EnvConfig.wrist_action must be one of"):
        load_checkpoint(path)
    tracking.write_text(original)
    _edit_json(tracking, lambda t: t["env"]["reward"].update(wrist_pos=[1.0]))
    with pytest.raises(ValueError, match=r"env.reward.wrist_pos: expected a list of 2, got \[1.0\]"):
        load_checkpoint(path)
    tracking.write_text(original)
    _edit_json(tracking, lambda t: t["env"].pop("ema"))  # written by older code: today's default, and said so
    assert load_checkpoint(path).defaulted == ("env.ema",)
    _edit_json(tracking, lambda t: t.pop("format_version"))
    with pytest.raises(ValueError, match=r"tracking.json: format 1 \(EnvConfig overrides only\), this code reads"):
        load_checkpoint(path)


def test_upgrade_format1_keeps_the_weights(tmp_path):
    folder = tmp_path / "old"
    shutil.copytree(bundled_policy("mlp_demo"), folder)
    weights = (folder / "model.safetensors").read_bytes()
    old = {"target": "demo", "env": {"thresholds": "test", "ema": 0.5}, "arch": "mlp", "iteration": 2, "seed": 1}
    (folder / "tracking.json").write_text(json.dumps(old))
    upgrade_format1(folder, resolved={"num_envs": 32, "seed": 1}, note="test")
    ckpt = load_checkpoint(folder)
    assert ckpt.env_config == EnvConfig(num_envs=32, seed=1, thresholds="test", ema=0.5)
    assert ckpt.meta == {"arch": "mlp", "iteration": 2, "seed": 1, "note": "test"}
    assert (folder / "model.safetensors").read_bytes() == weights
    with pytest.raises(ValueError, match="already format 2"):
        upgrade_format1(folder)


def _patch_default(monkeypatch, cls, name, value):
    """Change the default of dataclass field ``name`` so that ``cls()`` gets ``value``."""
    monkeypatch.setattr(cls.__dataclass_fields__[name], "default", value)
    params = list(inspect.signature(cls.__init__).parameters)[1:]
    defaults = list(cls.__init__.__defaults__)
    defaults[params.index(name) - (len(params) - len(defaults))] = value
    monkeypatch.setattr(cls.__init__, "__defaults__", tuple(defaults))


def _one_step(ckpt, dataset):
    """The policy's action at reset, and the obs and reward of the env step it takes (the obs hold the
    joint angles that the decoded, EMA-smoothed action drove the fingers to)."""
    cfg = dataclasses.replace(ckpt.env_config, num_envs=1, random_start=False, thresholds="test")
    env = TrackingEnv(load_episodes(DemoDataset(dataset)), cfg, make_target_source(ckpt.target))
    obs = env.reset()
    action = ckpt.policy.act({k: torch.from_numpy(v) for k, v in obs.items()}, deterministic=True)
    next_obs, reward, *_ = env.step(action.numpy())
    env.close()
    return {"action": action.numpy(), "reward": reward, **next_obs}


def test_bundled_policy_ignores_a_changed_env_default(cut_dataset, monkeypatch):
    folder = bundled_policy("mlp_demo")
    before = load_checkpoint(folder)
    assert before.target == "demo" and before.env_config.thresholds == "train" and before.defaulted == ()
    ref = _one_step(before, cut_dataset)
    _patch_default(monkeypatch, EnvConfig, "ema", 0.95)
    _patch_default(monkeypatch, EnvConfig, "joint_residual_scale", 0.1)
    assert EnvConfig().ema == 0.95 and EnvConfig().joint_residual_scale == 0.1  # the default did change
    after = load_checkpoint(folder)
    assert after.env_config == before.env_config and after.env_config.ema == 0.6
    again = _one_step(after, cut_dataset)
    for k in ref:
        np.testing.assert_array_equal(again[k], ref[k], err_msg=k)
    # what the format-1 folder (overrides only) would have done now: another step (today's defaults, e.g.
    # the grasp squeeze or the finger gains of the suite, may change even the first action)
    overrides = {"wrist_action": "pose", "action_base": "target", "thresholds": "test"}
    old_way = _one_step(dataclasses.replace(before, env_config=EnvConfig(**overrides)), cut_dataset)
    assert not np.array_equal(old_way["proprio"], ref["proprio"])


def test_runner_resume_drops_half_written_checkpoints(cut_dataset, tmp_path):
    cfg = TrainConfig(data=str(cut_dataset), out=str(tmp_path / "run"), target="demo", arch="mlp", num_envs=2,
                      horizon=4, iterations=2, checkpoint_every=1, split="all", seed=1,
                      ppo=PPOHyperParams(minibatch=8, epochs=1), policy={"mlp_hidden": (16,), "value_hidden": (8,)},
                      env={"thresholds": "test"})  # fmt: skip
    rows = PPORunner(cfg).train(progress=False)
    run = tmp_path / "run"
    assert (run / "latest").read_text() == "checkpoints/iter_000002"
    ckpt = load_checkpoint(run / "checkpoints" / "iter_000002" / "policy")
    assert ckpt.env_config.num_envs == 2 and ckpt.env_config.thresholds == "test"
    assert ckpt.ppo["epochs"] == 1 and ckpt.meta["iteration"] == 2 and ckpt.meta["env_steps"] == 16
    # what a kill leaves: a half-written iter_3, a moved-aside folder, a latest temp, rows past the checkpoint
    (run / "checkpoints" / ".iter_000003.abc.tmp" / "policy").mkdir(parents=True)
    shutil.copytree(run / "checkpoints" / "iter_000001", run / "checkpoints" / "iter_000001.old")
    (run / ".latest.xyz.tmp").write_text("checkpoints/iter_0")
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({**rows[-1], "iteration": 3}) + "\n" + '{"iteration": 4, "rew')
    PPORunner(cfg)  # resumes from iter_2: nothing left to train
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["iter_000001", "iter_000002"]
    assert not list(run.glob(".latest.*"))
    assert [json.loads(line)["iteration"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_checkpoints_record_the_demo_seeds_they_trained_on(cut_dataset, tmp_path, caplog):
    """Every checkpoint lists the (task, seed) demos its run trained on, over resumes on other data too, so
    evaluation can refuse to score it on them; a checkpoint without the list still loads (None = unknown)."""
    other = tmp_path / "seed1"  # cut_dataset holds cut_bread seed 0
    with DatasetWriter(other, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=["cut_bread"]) as w:
        for frames, episode, meta, _ in iter_demos(["cut_bread"], 1, seed=1, render=False):
            w.add_episode(frames, episode, meta)
    run = tmp_path / "run"
    cfg = TrainConfig(data=str(cut_dataset), out=str(run), arch="mlp", num_envs=2, horizon=4, iterations=1,
                      split="all", ppo=PPOHyperParams(minibatch=8, epochs=1),
                      policy={"mlp_hidden": (16,), "value_hidden": (8,)})  # fmt: skip
    PPORunner(cfg).train(progress=False)
    first = load_checkpoint(run / "checkpoints" / "iter_000001" / "policy")
    assert first.train_seeds == {"cut_bread": frozenset({0})} and first.meta["split"] == "all"
    PPORunner(dataclasses.replace(cfg, data=str(other), iterations=2)).train(progress=False)  # resumed on seed 1
    second = run / "checkpoints" / "iter_000002" / "policy"
    assert load_checkpoint(second).train_seeds == {"cut_bread": frozenset({0, 1})}
    assert json.loads((second / "tracking.json").read_text())["train_seeds"] == {"cut_bread": [0, 1]}
    # a resume from a checkpoint that recorded none cannot know what came before: it records none either
    _edit_json(second / "tracking.json", lambda t: t.pop("train_seeds"))
    assert load_checkpoint(second).train_seeds is None
    PPORunner(dataclasses.replace(cfg, iterations=3)).train(progress=False)
    assert load_checkpoint(run / "checkpoints" / "iter_000003" / "policy").train_seeds is None
    assert "records no training seeds" in caplog.text
    # the shipped policies record theirs: the training split of seeds 0–39 of the six training tasks
    shipped = load_checkpoint(bundled_policy("mlp_demo")).train_seeds
    assert sorted(shipped) == sorted(registered_tasks("train"))
    assert all(seeds == frozenset(s for s in range(40) if s % 5 != 4) for seeds in shipped.values())


def test_malformed_train_seeds_is_one_clear_line(saved):
    _, path = saved
    _edit_json(path / "tracking.json", lambda t: t.update(train_seeds={"cut_bread": ["0"]}))
    with pytest.raises(ValueError, match=r"tracking.json: 'train_seeds' must map task names to lists of integer"):
        load_checkpoint(path)
