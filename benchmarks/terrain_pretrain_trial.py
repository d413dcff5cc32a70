"""Pretraining trial for the terrain recipe: does EfficientNet-B0 from scratch reach the target, and how fast?

Trains exactly as ``tasknet_edge.task_models.fit_classifier`` does with the recipe's
``pretrain_kwargs`` (AdamW, one-cycle cosine schedule with 20% warm-up, per-batch flips and
90-degree rotations, label smoothing), but logs valid *and* test accuracy after every epoch and
checkpoints each epoch (state dicts only), resuming from the last checkpoint when re-run.

    nohup python -m benchmarks.terrain_pretrain_trial --out /tmp/terrain_trial > /tmp/terrain_trial.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torch import nn


def evaluate(model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> float:
    from tasknet_edge.task_models import accuracy, predict_logits

    return accuracy(predict_logits(model, x, batch_size=256), y)


def main(argv: list[str] | None = None) -> None:
    from tasknet_edge.recipes.terrain import RECIPE
    from tasknet_edge.task_models import flip_rot_augment

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/terrain_trial"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=None,
                    help="default: the recipe's pretrain_kwargs (keep it unchanged when resuming)")
    ap.add_argument("--train-limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    kw = dict(RECIPE.pretrain_kwargs)
    if args.epochs:
        kw["epochs"] = args.epochs
    epochs, bs = int(kw["epochs"]), int(kw["batch_size"])
    args.out.mkdir(parents=True, exist_ok=True)
    log_path, ckpt_path = args.out / "trial.log", args.out / "checkpoint.pt"

    def log(msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        with open(log_path, "a") as f:
            f.write(line + "\n")

    t0 = time.time()
    data = RECIPE.load_data()
    x, y = torch.as_tensor(data.train.x), torch.as_tensor(data.train.y)
    if args.train_limit:
        x, y = x[:args.train_limit], y[:args.train_limit]
    xv, yv = torch.as_tensor(data.valid.x), torch.as_tensor(data.valid.y)
    xt, yt = torch.as_tensor(data.test.x), torch.as_tensor(data.test.y)
    log(f"data: {data.source}; train {len(x)}, valid {len(xv)}, test {len(xt)} ({time.time() - t0:.0f} s); "
        f"threads {args.threads}; kwargs {json.dumps(kw)}")

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    model = RECIPE.build_task_model()
    opt = torch.optim.AdamW(model.parameters(), lr=kw["lr"], weight_decay=kw["weight_decay"])
    steps = epochs * ((len(x) + bs - 1) // bs)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=kw["lr"], total_steps=steps, pct_start=0.2)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=kw.get("label_smoothing", 0.0))
    history: list[dict] = []
    start, train_seconds = 0, 0.0
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=True)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        gen.set_state(ck["gen"])
        history, start, train_seconds = json.loads(ck["history"]), int(ck["epoch"]), float(ck["train_seconds"])
        log(f"resumed from {ckpt_path} after epoch {start}")

    for epoch in range(start, epochs):
        te = time.time()
        model.train()
        perm = torch.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x), bs):
            idx = perm[i:i + bs]
            loss = loss_fn(model(flip_rot_augment(x[idx], gen)), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        train_seconds += time.time() - te
        va, ta = evaluate(model, xv, yv), evaluate(model, xt, yt)
        history.append({"epoch": epoch + 1, "train_loss": total / len(x), "valid_accuracy": va, "test_accuracy": ta,
                        "epoch_seconds": time.time() - te})
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "gen": gen.get_state(), "epoch": epoch + 1, "history": json.dumps(history),
                    "train_seconds": train_seconds}, tmp)
        tmp.replace(ckpt_path)  # checkpoint first, then log: a logged epoch is always resumable
        log(f"epoch {epoch + 1}/{epochs}: train loss {total / len(x):.4f}, valid {va:.4f}, test {ta:.4f}, "
            f"{time.time() - te:.0f} s")
    if history:
        model.eval()
        with torch.no_grad():
            pred = torch.cat([model(xt[i:i + 256]).argmax(1) for i in range(0, len(xt), 256)])
        conf = torch.zeros(RECIPE.num_classes, RECIPE.num_classes, dtype=torch.int64)
        conf.index_put_((yt, pred), torch.ones_like(yt), accumulate=True)
        log("test confusion (rows: true, cols: predicted): " + "; ".join(
            f"{name}: {conf[i].tolist()}" for i, name in enumerate(RECIPE.classes)))
        log(f"done: test accuracy {history[-1]['test_accuracy']:.4f} after {epochs} epochs, "
            f"{train_seconds / 60:.1f} min of training")
        (args.out / "history.json").write_text(json.dumps(history, indent=2) + "\n")


if __name__ == "__main__":
    main()
