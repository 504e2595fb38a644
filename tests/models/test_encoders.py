"""Frozen visual encoders and their feature cache: the contract every registered encoder keeps (shapes,
resizing, frozen params), EfficientNet-Lite0's padding, weight mapping and one-line weight errors, DINOv2
loading from local folders and files only, and the cache encoding each frame once, atomically."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.data.schema import FRAME_FIELDS, resolve_shape
from dexfuture.models.encoders import (
    ENCODERS,
    EncoderWeightsError,
    FeatureCacheError,
    FrozenEncoder,
    ensure_features,
    make_encoder,
    open_feature_store,
)
from dexfuture.models.encoders.base import file_sha256
from dexfuture.models.encoders.cache import FEATURES_FILE, META_FILE, entry_name
from dexfuture.models.encoders.dinov2 import ARCHS, dinov2_config
from dexfuture.models.encoders.efficientnet_lite import (
    EfficientNetLite0,
    LiteTrunk,
    read_state_dict,
    reference_key_map,
    same_padding,
    shipped_weights_path,
)

CONTRACT = ("efficientnet_lite0", "dinov2_vits14")  # built and run below
CONFIG_ONLY = ("dinov2_vitb14", "dinov2_vitl14")  # checked by their Dinov2Config only (too slow to build here)


def one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    return msg


# ----------------------------------------------------------------------------- shared builds


@pytest.fixture(scope="module")
def lite0(vits_folder) -> FrozenEncoder:
    return build("efficientnet_lite0", vits_folder)


@pytest.fixture(scope="module")
def vits_folder(tmp_path_factory) -> Path:
    """A random-weight DINOv2 ViT-S/14 of the released config, saved in transformers format."""
    from transformers import Dinov2Model

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("dinov2") / "vits14"
    Dinov2Model(dinov2_config("dinov2_vits14")).save_pretrained(folder)
    return folder


_BUILT: dict[tuple[str, str], FrozenEncoder] = {}


def build(name: str, vits_folder: Path, precision: str = "fp32") -> FrozenEncoder:
    """The contract encoders, built once per module (they are frozen: no test can change them)."""
    if (name, precision) not in _BUILT:
        weights = vits_folder if name.startswith("dinov2") else None
        _BUILT[name, precision] = make_encoder(name, weights=weights, precision=precision)
    return _BUILT[name, precision]


# ----------------------------------------------------------------------------- registry + contract


def test_registry_covers_every_encoder_and_rejects_unknown_names():
    # the package's own encoders (tests may register small fakes of their own beside them)
    shipped = {name for name, builder in ENCODERS.items()
               if getattr(builder, "func", builder).__module__.startswith("dexfuture.")}  # partials: their func
    assert shipped == set(CONTRACT) | set(CONFIG_ONLY)
    with pytest.raises(ValueError) as info:
        make_encoder("resnet50")
    msg = one_line(info)
    assert "resnet50" in msg and all(name in msg for name in ENCODERS)
    with pytest.raises(ValueError, match="precision"):
        make_encoder("efficientnet_lite0", precision="fp16")


@pytest.mark.parametrize("name", CONTRACT)
@pytest.mark.parametrize("hw", [(224, 224), (96, 128)])
def test_contract(name, hw, vits_folder):
    enc = build(name, vits_folder)
    side = enc.input_size // enc.stride
    assert enc.grid == (side, side) and len(enc.weights_sha256) == 64
    rgb = torch.randint(0, 256, (2, *hw, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    out = enc(rgb)
    assert out.shape == (2, enc.feature_dim, side, side) and out.dtype == torch.float32
    assert torch.isfinite(out).all() and not out.requires_grad
    assert all(not p.requires_grad for p in enc.parameters())
    enc.train()  # a parent's .train() must not switch batch norm / dropout on
    assert not enc.training and not any(m.training for m in enc.modules())
    with pytest.raises(ValueError, match="uint8"):
        enc(rgb.float())


@pytest.mark.parametrize("name", CONTRACT)
def test_bf16_runs_bf16_and_stays_near_fp32(name, vits_folder):
    rgb = torch.randint(0, 256, (1, 224, 224, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    ref, enc = build(name, vits_folder, "fp32"), build(name, vits_folder, "bf16")
    assert all(p.dtype == torch.bfloat16 for p in enc.parameters())
    assert enc.preprocess(rgb).dtype == torch.bfloat16
    a, b = ref(rgb), enc(rgb)
    assert b.dtype == torch.float32 and enc.weights_sha256 == ref.weights_sha256
    assert ((a - b).norm() / a.norm()).item() < 0.2  # bf16 keeps ~3 digits; 11 blocks compound it to 3-9 %


def test_config_only_encoders_have_the_released_configs():
    facts = {"dinov2_vits14": (384, 12, 6), "dinov2_vitb14": (768, 12, 12), "dinov2_vitl14": (1024, 24, 16)}
    assert set(facts) == set(ARCHS)
    for name, (hidden, layers, heads) in facts.items():
        c = dinov2_config(name)
        assert (c.hidden_size, c.num_hidden_layers, c.num_attention_heads) == (hidden, layers, heads)
        assert (c.patch_size, c.mlp_ratio, c.layerscale_value, c.use_swiglu_ffn) == (14, 4, 1.0, False)


# ----------------------------------------------------------------------------- EfficientNet-Lite0


def test_tensorflow_same_padding():
    assert same_padding(224, 3, 2) == (0, 1)  # the stem: one zero after, none before
    assert same_padding(56, 5, 2) == (1, 2)
    assert same_padding(7, 3, 2) == (1, 1)  # odd size: symmetric
    assert same_padding(14, 5, 1) == (2, 2)  # stride 1, odd kernel: k // 2 each side (nn.Conv2d's padding)


def test_lite0_trunk_stops_at_stride_16_and_maps_every_reference_key(lite0):
    assert (lite0.feature_dim, lite0.input_size, lite0.stride) == (112, 224, 16)
    assert len(lite0.trunk.blocks) == 11 and lite0.trunk.blocks[0].expand is None
    state = read_state_dict(shipped_weights_path())
    wanted = {k for k in state if not k.endswith("num_batches_tracked")}
    wanted = {k for k in wanted if k.startswith(("_conv_stem", "_bn0")) or
              (k.startswith("_blocks.") and int(k.split(".")[1]) <= 10)}  # fmt: skip
    mapped = list(reference_key_map(LiteTrunk()).values())
    assert len(mapped) == len(set(mapped)) and set(mapped) == wanted
    assert lite0.weights_sha256 == file_sha256(shipped_weights_path())


def test_folding_batch_norm_keeps_the_function():
    torch.manual_seed(0)
    trunk = LiteTrunk()
    for m in trunk.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.1)
    trunk.eval()
    x = torch.randn(2, 3, 96, 96)
    with torch.no_grad():
        before = trunk(x)
        trunk.fold()
        after = trunk(x)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in trunk.modules())
    assert ((before - after).abs().max() / before.abs().max()).item() < 1e-4


def test_lite0_weight_errors_name_the_file_and_the_key(tmp_path):
    state = read_state_dict(shipped_weights_path())
    missing = dict(state)
    del missing["_blocks.7._depthwise_conv.weight"]
    torch.save(missing, tmp_path / "missing.pth")
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("efficientnet_lite0", weights=tmp_path / "missing.pth")
    msg = one_line(info)
    assert "missing.pth" in msg and "_blocks.7._depthwise_conv.weight" in msg

    bad = dict(state)
    bad["_blocks.2._project_conv.weight"] = torch.zeros(24, 96, 3, 3)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("efficientnet_lite0", weights=tmp_path / "bad.pth")
    msg = one_line(info)
    assert "bad.pth" in msg and "_blocks.2._project_conv.weight" in msg and "expected [24, 144, 1, 1]" in msg

    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    for path in (tmp_path / "junk.pth", tmp_path / "absent.pth"):
        with pytest.raises(EncoderWeightsError) as info:
            make_encoder("efficientnet_lite0", weights=path)
        assert path.name in one_line(info)


def test_lite0_without_weights_is_random_and_hashed_by_state():
    torch.manual_seed(0)
    a = EfficientNetLite0(precision="fp32")
    torch.manual_seed(1)
    b = EfficientNetLite0(precision="fp32")
    assert a.weights_sha256 != b.weights_sha256 and len(a.weights_sha256) == 64


# ----------------------------------------------------------------------------- DINOv2


def test_dinov2_patch_tokens_are_the_transformers_output(vits_folder):
    from transformers import Dinov2Model

    enc = make_encoder("dinov2_vits14", weights=vits_folder, precision="fp32")
    assert (enc.feature_dim, enc.input_size, enc.stride, enc.grid) == (384, 224, 14, (16, 16))
    assert enc.weights_sha256 == file_sha256(vits_folder / "model.safetensors")
    rgb = torch.randint(0, 256, (1, 224, 224, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    ref = Dinov2Model.from_pretrained(vits_folder, local_files_only=True).eval()
    with torch.no_grad():
        tokens = ref(pixel_values=enc.preprocess(rgb)).last_hidden_state  # (1, 1 + 256, 384)
    out = enc(rgb)
    assert out.shape == (1, 384, 16, 16)
    # cell (r, c) is patch r * 16 + c, CLS dropped
    assert torch.allclose(out[0, :, 3, 5], tokens[0, 1 + 3 * 16 + 5], atol=1e-5)
    assert torch.allclose(out.flatten(2).transpose(1, 2), tokens[:, 1:], atol=1e-5)

    single = make_encoder("dinov2_vits14", weights=vits_folder / "model.safetensors", precision="fp32")
    assert torch.equal(single(rgb), out) and single.weights_sha256 == enc.weights_sha256


def test_dinov2_needs_local_weights(tmp_path):
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("dinov2_vits14")
    msg = one_line(info)
    assert "dinov2_vits14 needs weights: pass --encoder-weights PATH" in msg
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("dinov2_vits14", weights=tmp_path / "nowhere")
    msg = one_line(info)
    assert "a transformers Dinov2Model folder or .safetensors" in msg
    assert f"{tmp_path / 'nowhere'} does not exist" in msg
    (tmp_path / "empty").mkdir()
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("dinov2_vits14", weights=tmp_path / "empty")
    assert "config.json" in one_line(info)
    (tmp_path / "w.bin").write_bytes(b"x")
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("dinov2_vits14", weights=tmp_path / "w.bin")
    assert "w.bin" in one_line(info)


def test_dinov2_weights_of_another_size_name_the_field(vits_folder, tmp_path):
    for weights in (vits_folder, vits_folder / "model.safetensors"):
        with pytest.raises(EncoderWeightsError) as info:
            make_encoder("dinov2_vitb14", weights=weights)
        msg = one_line(info)
        assert "hidden_size=768" in msg and "hidden_size=384" in msg and str(weights) in msg

    edited = tmp_path / "vits_as_vitl"
    shutil.copytree(vits_folder, edited)
    config = json.loads((edited / "config.json").read_text())
    config["num_attention_heads"] = 12
    (edited / "config.json").write_text(json.dumps(config))
    with pytest.raises(EncoderWeightsError) as info:
        make_encoder("dinov2_vits14", weights=edited)
    assert "num_attention_heads" in one_line(info)


# ----------------------------------------------------------------------------- feature cache


class CountingEncoder(FrozenEncoder):
    """A tiny deterministic encoder: 1×1 conv then 4×4 average pooling; counts the frames it encodes."""

    name = "counting"
    feature_dim = 5
    input_size = 16
    stride = 4

    def __init__(self, seed: int = 0, fail_at_call: int | None = None, precision: str = "fp32") -> None:
        super().__init__(precision=precision)
        torch.manual_seed(seed)
        self.conv = nn.Conv2d(3, self.feature_dim, 1)
        self.frames, self.calls, self.fail_at_call = 0, 0, fail_at_call
        self._freeze()

    def features(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        if self.calls == self.fail_at_call:
            raise RuntimeError("encoder crashed")
        self.frames += x.shape[0]
        return nn.functional.avg_pool2d(self.conv(x), self.stride)


LENGTHS = (7, 12, 9)  # 28 frames; batches of 5 straddle episode boundaries
IMAGE = (12, 10)


def write_dataset(path: Path, *, lengths=LENGTHS, image_size=IMAGE, seed: int = 0, overwrite: bool = False) -> Path:
    rng = np.random.default_rng(seed)
    dims = {"E": 2, "A": 4, "H": image_size and image_size[0], "W": image_size and image_size[1]}
    with DatasetWriter(path, entity_slots=2, num_anchors=4, image_size=image_size, task_names=["cut_bread"],
                       overwrite=overwrite) as w:  # fmt: skip
        for T in lengths:
            frames = {}
            for name, spec in FRAME_FIELDS.items():
                if name in ("task_index", "frame_index", "timestamp") or (name == "rgb" and image_size is None):
                    continue
                shape = (T, *resolve_shape(spec, dims))
                frames[name] = (rng.integers(0, 256, shape, dtype=np.uint8) if spec.dtype == "uint8"
                                else rng.normal(size=shape).astype(np.float32))  # fmt: skip
            episode = {"entity_valid": np.array([True, False]), "entity_type": np.array([0, 1]),
                       "entity_bps": np.zeros((2, 128), np.float32), "entity_anchors_local": np.zeros((2, 4, 3)),
                       "entity_mass": np.ones(2, np.float32)}  # fmt: skip
            meta = {"task": "cut_bread", "split": "train", "seed": T, "entities": [{"name": "knife", "scale": 1.0}]}
            w.add_episode(frames, episode, meta)
    return path


@pytest.fixture
def dataset(tmp_path) -> DemoDataset:
    return DemoDataset(write_dataset(tmp_path / "ds"))


def close(cached: np.ndarray, direct: np.ndarray) -> None:
    """Equal up to float16 rounding (a batch of another size may round the last fp32 bit differently)."""
    assert cached.dtype == np.float16 and cached.shape == direct.shape
    np.testing.assert_allclose(cached.astype(np.float32), direct.astype(np.float32), rtol=2e-3, atol=2e-3)


def all_rgb(ds: DemoDataset) -> np.ndarray:
    return np.concatenate([ds.episode(i, fields="rgb")["rgb"] for i in range(ds.num_episodes)])


def test_each_frame_is_encoded_once_and_equals_a_direct_call(dataset):
    enc = CountingEncoder()
    store = ensure_features(dataset, enc, batch_size=5, progress=False)
    assert enc.frames == dataset.num_frames == 28 and enc.calls == 6
    assert store.path == dataset.path / "features" / entry_name(enc) and entry_name(enc).startswith("counting-")
    assert isinstance(store.features, np.memmap) and store.features.dtype == np.float16
    assert store.features.shape == (28, 5, 4, 4) and len(store) == 28
    assert (store.grid, store.stride, store.feature_dim, store.image_size) == ((4, 4), 4, 5, IMAGE)
    direct = enc(torch.from_numpy(all_rgb(dataset))).half().numpy()
    close(store.read(np.arange(28)), direct)
    rows = store.read([27, 0, 8])
    assert rows.shape == (3, 5, 4, 4) and rows.dtype == np.float16
    assert np.array_equal(rows, store.read(np.arange(28))[[27, 0, 8]])
    with pytest.raises(IndexError):
        store.read([28])

    meta = json.loads((store.path / META_FILE).read_text())
    assert meta["weights_sha256"] == enc.weights_sha256 and meta["num_frames"] == 28
    assert meta["grid"] == [4, 4] and meta["image_size"] == list(IMAGE) and meta["dtype"] == "float16"

    enc.frames = 0  # the direct call counted too
    again = ensure_features(DemoDataset(dataset.path), enc, batch_size=3, progress=False)
    assert enc.frames == 0  # nothing re-encoded
    close(again.read(np.arange(28)), direct)
    assert np.array_equal(open_feature_store(store.path).read([5]), direct[[5]])


def test_a_failed_write_leaves_no_entry(dataset, tmp_path):
    cache = tmp_path / "cache"
    with pytest.raises(RuntimeError, match="encoder crashed"):
        ensure_features(dataset, CountingEncoder(fail_at_call=3), cache_dir=cache, batch_size=5, progress=False)
    assert list(cache.iterdir()) == []  # neither the entry nor its temporary folder
    enc = CountingEncoder()
    ensure_features(dataset, enc, cache_dir=cache, batch_size=5, progress=False)
    assert enc.frames == 28 and [p.name for p in cache.iterdir()] == [entry_name(enc)]


def test_a_killed_write_leaves_no_entry(dataset, tmp_path):
    """SIGKILL mid-encoding (no clean-up runs): only a hidden .tmp folder remains, never the entry."""
    cache = tmp_path / "cache"
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_encoders import CountingEncoder
        from dexfuture.data.io import DemoDataset
        from dexfuture.models.encoders import ensure_features

        class Killed(CountingEncoder):
            def features(self, x):
                if self.calls == 2:
                    os.kill(os.getpid(), signal.SIGKILL)
                return super().features(x)

        ensure_features(DemoDataset({str(dataset.path)!r}), Killed(), cache_dir={str(cache)!r}, batch_size=5,
                        progress=False)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    enc = CountingEncoder()
    assert not (cache / entry_name(enc)).exists()
    assert all(p.name.startswith(".") and p.name.endswith(".tmp") for p in cache.iterdir())
    ensure_features(dataset, enc, cache_dir=cache, batch_size=5, progress=False)
    assert enc.frames == 28 and np.isfinite(open_feature_store(cache / entry_name(enc)).features).all()


def test_other_weights_make_another_entry(dataset):
    a, b = CountingEncoder(seed=0), CountingEncoder(seed=1)
    sa = ensure_features(dataset, a, progress=False)
    sb = ensure_features(dataset, b, progress=False)
    assert a.weights_sha256 != b.weights_sha256 and sa.path != sb.path
    assert a.frames == b.frames == 28
    assert sorted(p.name for p in (dataset.path / "features").iterdir()) == sorted([sa.path.name, sb.path.name])
    assert not np.array_equal(sa.read([0]), sb.read([0]))


def test_stale_entry_is_a_one_line_error_until_overwritten(dataset, tmp_path):
    cache = tmp_path / "cache"
    enc = CountingEncoder()
    ensure_features(dataset, enc, cache_dir=cache, progress=False)

    # same frame count, other images: the checksum catches it
    changed = DemoDataset(write_dataset(dataset.path, seed=1, overwrite=True))
    with pytest.raises(FeatureCacheError) as info:
        ensure_features(changed, enc, cache_dir=cache, progress=False)
    msg = one_line(info)
    assert str(cache / entry_name(enc)) in msg and "dataset_checksum" in msg
    assert "delete the folder" in msg and "overwrite=True" in msg

    longer = DemoDataset(write_dataset(tmp_path / "longer", lengths=(7, 12, 10)))
    with pytest.raises(FeatureCacheError) as info:
        ensure_features(longer, enc, cache_dir=cache, progress=False)
    assert "num_frames: cached 28, now 29" in one_line(info)

    bf16 = CountingEncoder(precision="bf16")  # same weights, so the same entry: bf16 features must not pass as fp32
    assert entry_name(bf16) == entry_name(enc)
    with pytest.raises(FeatureCacheError) as info:
        ensure_features(dataset, bf16, cache_dir=cache, progress=False)
    assert "precision: cached fp32, now bf16" in one_line(info)

    store = ensure_features(changed, enc, cache_dir=cache, progress=False, overwrite=True)
    assert enc.frames == 56  # re-encoded once
    close(store.read([0]), enc(torch.from_numpy(all_rgb(changed)[:1])).half().numpy())
    assert [p.name for p in cache.iterdir()] == [entry_name(enc)]


def test_dataset_without_rgb_and_broken_entries(tmp_path):
    bare = DemoDataset(write_dataset(tmp_path / "bare", image_size=None))
    with pytest.raises(FeatureCacheError) as info:
        ensure_features(bare, CountingEncoder(), progress=False)
    assert str(bare.path) in one_line(info)

    with pytest.raises(FeatureCacheError) as info:
        open_feature_store(tmp_path / "nothing")
    assert "not found" in one_line(info)

    ds = DemoDataset(write_dataset(tmp_path / "ds"))
    store = ensure_features(ds, CountingEncoder(), progress=False)
    np.save(store.path / FEATURES_FILE, np.zeros((3, 5, 4, 4), np.float16))
    with pytest.raises(FeatureCacheError) as info:
        open_feature_store(store.path)
    assert "delete the folder" in one_line(info)


def test_efficientnet_features_through_the_cache(tmp_path, lite0):
    ds = DemoDataset(write_dataset(tmp_path / "ds", lengths=(3, 2), image_size=(48, 64)))
    store = ensure_features(ds, lite0, batch_size=4, progress=False)
    assert store.features.shape == (5, 112, 14, 14) and store.path.name == entry_name(lite0)
    direct = lite0(torch.from_numpy(all_rgb(ds))).half().numpy()
    close(store.read(np.arange(5)), direct)
