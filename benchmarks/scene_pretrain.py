"""Pre-train the terrain task net with the auxiliary scene head, to study how general f's features must be.

The experiment behind the README's "Why the paper's 5c gap does not appear on the synthetic terrain":
``fit_classifier(scene_weight=W)`` with the recipe's other pre-training settings; the head (the 8x8 image
layout from the last feature map) is dropped, and the classifier's weights are written to
``<out>/task_model.pt`` with ``scene_pretrain.json`` (test accuracy, history, manifest).  It does not touch
the stored task net.  To measure with it, adopt it under another home:

    python -m tasknet_edge.benchmarks.scene_pretrain --weight 1 --out runs/scene-w1      # ~34 min, 1 thread
    export TASKNET_HOME=/tmp/scene-home
    tasknet pretrain terrain --weights runs/scene-w1/task_model.pt   # needs >= 90% test accuracy
    python -m tasknet_edge.benchmarks.feature_probe --cut 5c
    tasknet train terrain --cut 5c --scheme task-aware,task-agnostic --z 16 --out runs/scene-w1-5c

Measured (16 epochs): W=1: f 90.00%, 5c PCA-16 87.88%, task-aware Z=16 89.88% vs task-agnostic 86.44%
(60 epochs); W=3: f 83.06%, PCA-16 68.00%.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weight", type=float, default=1.0, help="scene-head loss weight W (> 0)")
    ap.add_argument("--epochs", type=int, default=None, help="default: the recipe's (16)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.weight > 0 or (args.epochs is not None and args.epochs < 1):
        print("error: --weight must be > 0 and --epochs >= 1", file=sys.stderr)
        return 2
    import torch

    from tasknet_edge.artifacts import manifest, save_checkpoint, sha256_file, write_json
    from tasknet_edge.recipes.terrain import RECIPE
    from tasknet_edge.task_models import accuracy, fit_classifier, predict_logits

    torch.set_num_threads(args.threads)
    kw = {**RECIPE.pretrain_kwargs, "scene_weight": args.weight}
    if args.epochs:
        kw["epochs"] = args.epochs
    data = RECIPE.load_data()
    torch.manual_seed(args.seed)  # initial weights from the seed, as in tasknet pretrain
    model = RECIPE.build_task_model()
    t0 = time.time()
    hist = fit_classifier(model, data, seed=args.seed, progress=True, **kw)
    model.eval()
    test_acc = accuracy(predict_logits(model, data.test.x, batch_size=256), data.test.y)
    weights = args.out / "task_model.pt"
    save_checkpoint(weights, {"state_dict": model.state_dict(), "history": hist["history"]})
    write_json(args.out / "scene_pretrain.json", {
        "test_accuracy": test_acc, "train_seconds": time.time() - t0, "history": hist["history"],
        "weights_sha256": sha256_file(weights),
        "manifest": manifest({"recipe": RECIPE.name, "seed": args.seed, **kw}, {"data": data.sha256})})
    print(f"scene weight {args.weight}: test accuracy {test_acc:.4f} -> {weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
