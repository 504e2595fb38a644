"""Speed of the future-state predictor on this machine: encoder ms/frame (fp32, bf16), predictor forward ms
at batch 1 with and without the encoder (one receding-horizon refresh), and training windows/s.

    python benchmarks/predictor.py [--batch 32] [--repeats 5] [--hidden 384] [--layers 4] [--train-horizons 3]
                                   [--device cuda]

It uses random inputs of the real shapes (9 frames, 2 × 28 links, 4 entity slots of 16
anchors, 224 px frames). Numbers are medians over --repeats after one warm-up; run nothing else beside it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from dexfuture.models.encoders import make_encoder
from dexfuture.models.precision import resolve_precision
from dexfuture.models.predictor.config import PredictorConfig
from dexfuture.models.predictor.loss import predictor_loss
from dexfuture.models.predictor.model import FuturePredictor

_SYNC = [lambda: None]  # waits for the device's queued work (CUDA) before a clock is read


def _median_ms(fn, repeats: int) -> float:
    fn()
    _SYNC[0]()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _SYNC[0]()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def random_inputs(c: PredictorConfig, b: int, device: str = "cpu") -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in _random_inputs(c, b).items()}


def _random_inputs(c: PredictorConfig, b: int) -> dict[str, torch.Tensor]:
    t, e, a = c.num_frames, c.entity_slots, c.num_anchors
    uv = torch.tensor([c.image_size[1], c.image_size[0]], dtype=torch.float32)
    q = torch.nn.functional.normalize
    return {
        "features": torch.randn(b, t, c.feature_dim, *c.feature_grid),
        "link_pos": torch.randn(b, t, 2, 28, 3) * 0.1 + torch.tensor(c.pos_center),
        "link_vel": torch.randn(b, t, 2, 28, 3) * 0.1, "link_uv": torch.rand(b, t, 2, 28, 2) * uv,
        "wrist_quat": q(torch.randn(b, t, 2, 4), dim=-1), "wrist_ang_vel": torch.randn(b, t, 2, 3),
        "joint_pos": torch.randn(b, t, 2, 22), "tip_entity_dist": torch.rand(b, t, 2, 5) * 0.03,
        "entity_pos": torch.randn(b, t, e, 3) * 0.1, "entity_quat": q(torch.randn(b, t, e, 4), dim=-1),
        "entity_lin_vel": torch.randn(b, t, e, 3), "entity_ang_vel": torch.randn(b, t, e, 3),
        "entity_uv": torch.rand(b, t, e, 2) * uv, "anchor_pos": torch.randn(b, t, e, a, 3) * 0.1,
        "anchor_uv": torch.rand(b, t, e, a, 2) * uv, "entity_valid": torch.tensor([[1, 1, 0, 0]] * b).bool(),
        "entity_type": torch.tensor([[0, 1, 0, 0]] * b), "entity_bps": torch.rand(b, e, 128),
        "frame_valid": torch.ones(b, t, dtype=torch.bool),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--hidden", type=int, default=384)
    ap.add_argument("--train-horizons", type=int, default=3, help="a training step on this many of the horizons")
    ap.add_argument("--precision", default="auto", help="auto | fp32 | bf16 (auto: bf16 only on native bf16 units)")
    ap.add_argument("--device", default="cpu", help="torch device of the encoder and predictor (cpu, cuda)")
    args = ap.parse_args()
    device = args.device
    precision = "bf16" if device.startswith("cuda") and args.precision == "auto" else resolve_precision(args.precision)
    bf16 = precision == "bf16"
    autocast_device = "cuda" if device.startswith("cuda") else "cpu"
    if device.startswith("cuda"):
        _SYNC[0] = torch.cuda.synchronize
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, device {device}, {torch.get_num_threads()} CPU threads")

    rgb1 = torch.randint(0, 256, (1, 224, 224, 3), dtype=torch.uint8, device=device)
    rgb8 = torch.randint(0, 256, (8, 224, 224, 3), dtype=torch.uint8, device=device)
    encoders = {}
    for encoder_precision in ("fp32", "bf16"):
        enc = make_encoder("efficientnet_lite0", precision=encoder_precision).to(device)
        encoders[encoder_precision] = enc
        ms1 = _median_ms(lambda enc=enc: enc(rgb1), args.repeats)
        ms8 = _median_ms(lambda enc=enc: enc(rgb8), args.repeats) / 8
        print(f"encoder efficientnet_lite0 {encoder_precision}: {ms1:.1f} ms/frame at batch 1, "
              f"{ms8:.1f} ms/frame at batch 8")  # fmt: skip

    c = PredictorConfig(hidden_dim=args.hidden, num_layers=args.layers)
    model = FuturePredictor(c).eval().to(device)
    print(f"predictor: {sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters, hidden {c.hidden_dim}, "
          f"{c.num_layers} blocks, {c.num_frames} frames × 58 tokens, {len(c.horizons)} horizons")  # fmt: skip
    inp1 = random_inputs(c, 1, device)

    def forward(inputs):
        with torch.no_grad(), torch.autocast(autocast_device, dtype=torch.bfloat16, enabled=bf16):
            return model(inputs)

    fwd = _median_ms(lambda: forward(inp1), args.repeats)
    enc = encoders[precision]

    def refresh():  # a receding-horizon refresh: encode the newest frame (the other 8 are cached), predict
        feats = enc(rgb1)
        inputs = dict(inp1)
        inputs["features"] = torch.cat([inp1["features"][:, 1:], feats[:, None]], dim=1)
        return forward(inputs)

    full = _median_ms(refresh, args.repeats)
    print(f"predictor forward, batch 1, {precision}: {fwd:.1f} ms without the encoder, {full:.1f} ms with one new "
          f"frame encoded ({1e3 / full:.1f} refreshes/s)")  # fmt: skip

    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    inp = random_inputs(c, args.batch, device)
    with torch.no_grad():
        pred = model(inp)["pred"]
    targets = {k: v + 0.01 * torch.randn_like(v) for k, v in pred.items()}
    targets["wrist_pos"], targets["wrist_lin_vel"] = targets["link_pos"][..., 0, :], targets["link_vel"][..., 0, :]
    targets["future_mask"] = torch.ones(args.batch, len(c.horizons), dtype=torch.bool, device=device)

    def step(horizon_ids=None):
        with torch.autocast(autocast_device, dtype=torch.bfloat16, enabled=bf16):
            out = model(inp if horizon_ids is None else {**inp, "horizon_ids": horizon_ids})
        loss, _ = predictor_loss(out, targets, model.heads, c)
        opt.zero_grad()
        loss.backward()
        opt.step()

    ms = _median_ms(step, args.repeats)
    subset = torch.arange(0, len(c.horizons), max(1, len(c.horizons) // args.train_horizons))[: args.train_horizons]
    subset = subset.to(device)
    ms_sub = _median_ms(lambda: step(subset), args.repeats)
    print(f"training step, batch {args.batch}, {precision}: {ms:.0f} ms = {args.batch / ms * 1e3:.1f} windows/s on "
          f"all {len(c.horizons)} horizons, {ms_sub:.0f} ms = {args.batch / ms_sub * 1e3:.1f} windows/s on "
          f"{len(subset)} (--train-horizons; model only, random inputs)")  # fmt: skip


if __name__ == "__main__":
    main()
