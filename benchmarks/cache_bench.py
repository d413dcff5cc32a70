"""Why the prefix feature cache exists: codec training steps with cached features vs. the prefix every step.

EfficientNet-B0 (8 classes, 64x64 input) cut after block 5c; a codec sized by ``feature_codec_kwargs``
(Z = 16) is trained for a few Adam steps two ways, on the same random images:

* ``recompute``: every step runs the frozen prefix on the batch, then the codec step;
* ``cached``:    the prefix ran once (:func:`tasknet_edge.train.cache.cached_features`, timed
  separately as the one-off cost); every step reads its batch from the memory-mapped ``.npy``.

Two losses: ``feature`` (MSE on the feature map: the authors' task-agnostic fit on cached feature maps)
and ``task`` (KL between the frozen suffix's outputs on decoded and true features: the task-aware loss;
the targets f(x) are cached with the features, but the suffix still runs forward and backward on the
decoded features every step, so its speed-up is bounded by the suffix's share of the work).

    python benchmarks/cache_bench.py [--steps 10] [--batch 64] [--n 512] [--loss both] [--threads 1]

Both paths run as training does: channels-last convolutions, the frozen halves with folded batch norms.
Prints the step times and the speed-ups; exit status 1 when the feature-loss speed-up is below 3x (the
task-loss one is printed with its verdict: it swings 2.4-3.4x between runs on a shared 2-core machine).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time

import numpy as np
import torch
from torch import nn

from tasknet_edge.bench.figures import record
from tasknet_edge.codec.codec import Codec
from tasknet_edge.models.store import folded_copy
from tasknet_edge.split.cut import feature_codec_kwargs, split_model
from tasknet_edge.train.cache import cache_key, cached_features
from tasknet_edge.train.hardware import channels_last, use_bf16
from tasknet_edge.train.options import PRECISIONS


def _b0(image_size: int) -> nn.Module:
    from efficientnet_pytorch import EfficientNet

    torch.manual_seed(0)
    m = EfficientNet.from_name("efficientnet-b0", num_classes=8, image_size=image_size)
    m.set_swish(memory_efficient=False)
    return m.eval()


def _step_times(get_feats, get_target, codec, suffix, loss: str, steps: int, batch: int, n: int,
                bf16: bool = False, warmup: int = 2) -> list[float]:
    opt = torch.optim.Adam(codec.parameters(), lr=1e-3)
    times = []
    rng = np.random.default_rng(0)
    for i in range(warmup + steps):
        idx = np.sort(rng.choice(n, size=batch, replace=False))
        t = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):  # as the training loop runs it
            feats = channels_last(get_feats(idx).float())
            x_hat, _, _ = codec(feats)
            if loss == "feature":
                obj = nn.functional.mse_loss(x_hat.float(), feats)
            else:
                target = get_target(idx, feats)
                obj = nn.functional.kl_div(torch.log_softmax(suffix(x_hat).float(), dim=1), target,
                                           log_target=True, reduction="batchmean")
        opt.zero_grad(set_to_none=True)
        obj.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    return times


def _speedups(args, sp, x: np.ndarray, feats: np.ndarray, build_s: float, bf16: bool) -> dict[str, float]:
    """Codec training steps at the cut, the prefix recomputed against cached features, per loss."""
    # training steps run the frozen suffix with its batch norms folded (context.build_context)
    train_suffix, _ = folded_copy(sp.suffix, channels_last(torch.from_numpy(np.array(feats[:16]))))
    train_suffix.to(memory_format=torch.channels_last)

    # the baseline gets the same folding for its prefix: the cache alone is what is measured
    fast_prefix, _ = folded_copy(sp.prefix, channels_last(torch.from_numpy(x[:16])))
    fast_prefix.to(memory_format=torch.channels_last)

    def recompute(idx):
        with torch.no_grad():
            return fast_prefix(channels_last(torch.from_numpy(x[idx])))

    def cached(idx):
        return torch.from_numpy(np.ascontiguousarray(feats[idx]))

    def target_now(idx, f):  # y = f(x): the frozen task net's own output, recomputed
        with torch.no_grad():
            return torch.log_softmax(train_suffix(f), dim=1)

    with torch.no_grad():  # ... or computed once with the cache: it is as constant as the features
        targets = torch.cat([torch.log_softmax(sp.suffix(torch.from_numpy(np.array(feats[i:i + 256]))), 1)
                             for i in range(0, args.n, 256)])

    def target_cached(idx, f):
        return targets[torch.from_numpy(idx)]

    speedups = {}
    for loss in (("feature", "task") if args.loss == "both" else (args.loss,)):
        res = {}
        for name, fn, tg in (("recompute", recompute, target_now), ("cached", cached, target_cached)):
            torch.manual_seed(0)
            codec = Codec(sp.feature_shape, args.z, **feature_codec_kwargs(sp.feature_shape, args.z)).to(
                memory_format=torch.channels_last)
            res[name] = statistics.median(_step_times(fn, tg, codec, train_suffix, loss, args.steps,
                                                      args.batch, args.n, bf16))
        speedups[loss] = res["recompute"] / res["cached"]
        breakeven = build_s / max(1e-9, res["recompute"] - res["cached"])
        print(f"{loss:>7} loss: recompute {1e3 * res['recompute']:.1f} ms/step, cached "
              f"{1e3 * res['cached']:.1f} ms/step -> speed-up {speedups[loss]:.1f}x "
              f"(cache pays for itself after {breakeven:.0f} steps)")
    return speedups


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--n", type=int, default=512, help="training images (random, 3x64x64)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--cut", default="5c")
    ap.add_argument("--z", type=int, default=16)
    ap.add_argument("--loss", choices=("feature", "task", "both"), default="both")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precision", choices=PRECISIONS, default="fp32",
                    help="training arithmetic, as in 'tasknet train' (bf16: autocast, opt-in)")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    bf16 = use_bf16(args.precision)

    size = args.image_size
    model = _b0(size)
    sp = split_model(model, args.cut, (3, size, size))
    model.to(memory_format=torch.channels_last)  # as training runs the task net (both halves)
    x = np.random.default_rng(1).random((args.n, 3, size, size), dtype=np.float32)
    print(f"EfficientNet-B0 {size}x{size}, cut {sp.cut}, features {sp.feature_shape}, Z={args.z}, "
          f"batch {args.batch}, {args.steps} steps, {torch.get_num_threads()} thread(s), "
          f"{'bf16 autocast' if bf16 else 'float32'}")

    with tempfile.TemporaryDirectory() as d:
        key = cache_key("bench-random-init", sp.cut, "bench-random-data", (3, size, size))
        t = time.perf_counter()
        feats = cached_features(sp.prefix, x, d, key, batch_size=args.batch, progress=False)
        build_s = time.perf_counter() - t
        t = time.perf_counter()
        cached_features(sp.prefix, x, d, key, batch_size=args.batch, progress=False)
        reopen_s = time.perf_counter() - t
        print(f"cache: built once in {build_s:.2f} s ({args.n} images), reopened in {1e3 * reopen_s:.1f} ms")

        speedups = _speedups(args, sp, x, feats, build_s, bf16)
    for loss, x_ in speedups.items():
        print(f"[{'PASS' if x_ >= 3.0 else 'FAIL'}] {loss}-loss codec training at cut {sp.cut} >= 3x faster with the "
              f"cache: {x_:.1f}x")
    record("cache_bench", f"python -m tasknet_edge.benchmarks.cache_bench --precision {args.precision} --steps "
           f"{args.steps}", [(f"prefix cache, codec step at {sp.cut} ({loss} loss)", f"{x_:.1f}x faster")
                             for loss, x_ in speedups.items()], out_dir=args.figures)
    if "feature" in speedups and speedups["feature"] < 3.0:
        print("TARGET MISSED: feature-loss speed-up below 3x", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
