"""Training MPNet (the task network f) and the codecs at its embedding cut, and scoring them by planning.

* :func:`pretrain` -- MPNet's two stages: the contractive auto-encoder on obstacle clouds (MSE +
  1e-3 x the encoder's squared weights), then the planning MLP on the frozen embeddings, next-waypoint
  MSE over every step of the training split's expert paths.  The epoch with the best validation
  planning success is kept (validation selects; the test splits only report).
* :func:`train_codec` -- Algorithm 1 at the cut, f frozen: the task loss is the MSE between f's next
  waypoint from the decoded and from the original embedding (dropout off, the same (current, goal)
  side inputs; they never pass through the codec), plus lambda x the embedding's reconstruction MSE
  (tasknet); task-aware is lambda = 0, task-agnostic reconstruction alone.
* :func:`evaluate` -- plan every problem of a split with the (decoded) embeddings: success rate and path
  cost relative to the expert (:mod:`.planner`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn

from .dataset import PlanningSplit
from .envs import BOUND
from .nets import CAE_LAMBDA, MPNet, ObstacleDecoder, contractive_penalty, dropout_on
from .planner import metrics, plan_batch, ratio_text

Log = Callable[[str], None]


def _batches(n: int, batch_size: int, gen: torch.Generator):
    perm = torch.randperm(n, generator=gen)
    for i in range(0, n, batch_size):
        yield perm[i : i + batch_size]


@torch.no_grad()
def embed(encoder: nn.Module, clouds: np.ndarray, batch_size: int = 256) -> torch.Tensor:
    """Embeddings (E, 28) of clouds (E, 1400, 2)."""
    encoder.eval()
    x = torch.as_tensor(clouds, dtype=torch.float32).reshape(len(clouds), -1)
    return torch.cat([encoder(x[i : i + batch_size]) for i in range(0, len(x), batch_size)])


def planner_step(planner: nn.Module) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """The planner as the batched step function of :func:`.planner.plan_batch`, dropout on (MPNet)."""
    dropout_on(planner)

    @torch.no_grad()
    def step(z: np.ndarray, cur: np.ndarray, goal: np.ndarray) -> np.ndarray:
        t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
        return planner(t(z), t(cur), t(goal)).numpy()
    return step


def evaluate(step, z_env: np.ndarray, split: PlanningSplit, seed: int = 0, limit: int | None = None,
             max_steps: int = 80, replans: int = 10) -> dict[str, float]:
    """Plan the split's problems (the first ``limit``) with per-environment embeddings ``z_env`` (E, Z')."""
    sp = split.head(limit) if limit else split
    torch.manual_seed(seed)  # the dropout samples
    t0 = time.process_time()
    r = plan_batch(step, np.asarray(z_env)[sp.env], sp.start, sp.goal, sp.lo[sp.env], sp.hi[sp.env],
                   max_steps=max_steps, replans=replans)
    return {**metrics(r, sp.cost), "plan_cpu_seconds": time.process_time() - t0}


def pretrain(splits: dict[str, PlanningSplit], cae_clouds: np.ndarray, *, encoder_width: float,
             planner_width: float, dropout: float, move_scale: float | None = None,
             cae_epochs: int, epochs: int, lr: float = 1e-3, batch_size: int = 128, seed: int = 0,
             spacing: float | None = None, patience: int | None = None, valid_limit: int = 200,
             log: Log = print) -> tuple[MPNet, dict[str, Any]]:
    """Train MPNet (auto-encoder, then planner on the expert steps at most ``spacing`` long; stopped after
    ``patience`` epochs without a better validation success) and return it with its record."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = MPNet(encoder_width, planner_width, dropout, move_scale)
    t0 = time.process_time()
    clouds = torch.as_tensor(np.concatenate([cae_clouds, splits["train"].clouds]), dtype=torch.float32)
    clouds = clouds.reshape(len(clouds), -1)
    dec = ObstacleDecoder(encoder_width)
    opt = torch.optim.Adam([*net.encoder.parameters(), *dec.parameters()], lr=lr)
    history: list[dict[str, Any]] = []
    for ep in range(cae_epochs):
        net.encoder.train()
        tot = 0.0
        for idx in _batches(len(clouds), batch_size, gen):
            x = clouds[idx]
            loss = ((dec(net.encoder(x)) - x) / BOUND).pow(2).mean() + CAE_LAMBDA * contractive_penalty(net.encoder)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        history.append({"stage": "cae", "epoch": ep + 1, "loss": tot / len(clouds)})
        log(f"pretrain cae epoch {ep + 1}/{cae_epochs}: loss {tot / len(clouds):.5f}")
    cae_seconds = time.process_time() - t0
    net.encoder.requires_grad_(False)
    z_train = embed(net.encoder, splits["train"].clouds)
    z_valid = embed(net.encoder, splits["valid"].clouds).numpy()
    env, cur, goal, nxt = (torch.as_tensor(a) for a in splits["train"].steps(spacing))
    cur, goal, nxt = cur.float(), goal.float(), nxt.float()
    opt = torch.optim.Adam(net.planner.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    best: tuple[float, dict[str, torch.Tensor]] | None = None
    best_epoch = 0
    t1 = time.process_time()
    for ep in range(epochs):
        net.planner.train()
        tot = 0.0
        for idx in _batches(len(env), batch_size, gen):
            pred = net.planner(z_train[env[idx]], cur[idx], goal[idx])
            loss = ((pred - nxt[idx]) / BOUND).pow(2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        sched.step()
        va = evaluate(planner_step(net.planner), z_valid, splits["valid"], seed=seed, limit=valid_limit)
        history.append({"stage": "planner", "epoch": ep + 1, "loss": tot / len(env),
                        "valid_success": va["success_rate"], "valid_first_plan_success": va["first_plan_success"],
                        "valid_cost_ratio": va["cost_ratio"]})
        log(f"pretrain planner epoch {ep + 1}/{epochs}: loss {tot / len(env):.5f}, valid success "
            f"{va['success_rate']:.4f} (first plans {va['first_plan_success']:.4f}), cost ratio {ratio_text(va['cost_ratio'])}")
        if best is None or va["success_rate"] > best[0]:
            best = (va["success_rate"], {k: v.clone() for k, v in net.state_dict().items()})
            best_epoch = ep
        elif patience is not None and ep - best_epoch >= patience:
            log(f"pretrain planner: no better validation success in {patience} epochs; stopping")
            break
    assert best is not None
    net.load_state_dict(best[1])
    net.eval()
    return net, {"history": history, "train_samples": int(len(env)), "cae_clouds": int(len(clouds)),
                 "cae_cpu_seconds": cae_seconds, "planner_cpu_seconds": time.process_time() - t1,
                 "selected_epoch": best_epoch + 1}


def train_codec(net: MPNet, codec: nn.Module, splits: dict[str, PlanningSplit], *, objective: str, lam: float,
                epochs: int, lr: float = 2e-3, batch_size: int = 256, seed: int = 0, spacing: float | None = None,
                log: Log = print) -> dict[str, Any]:
    """Train ``codec`` at the embedding cut around the frozen ``net`` (``objective``: "task" + lam x
    reconstruction, or "recon" alone) on the expert steps f was trained on; returns the history."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net.eval()
    net.requires_grad_(False)
    e_train = embed(net.encoder, splits["train"].clouds)
    env, cur, goal, _ = (torch.as_tensor(a) for a in splits["train"].steps(spacing))
    cur, goal = cur.float(), goal.float()
    with torch.no_grad():
        y = torch.cat([net.planner(e_train[env[i : i + 4096]], cur[i : i + 4096], goal[i : i + 4096])
                       for i in range(0, len(env), 4096)])
    scale = e_train.std(0).clamp_min(1e-6)  # reconstruction per embedding value, in its own spread
    opt = torch.optim.Adam(codec.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    history = []
    for ep in range(epochs):
        codec.train()
        tot_t = tot_r = 0.0
        for idx in _batches(len(env), batch_size, gen):
            e = e_train[env[idx]]
            e_hat = codec(e)
            recon = ((e_hat - e) / scale).pow(2).mean()
            if objective == "recon":
                loss = recon
                task = torch.zeros(())
            else:
                task = ((net.planner(e_hat, cur[idx], goal[idx]) - y[idx]) / BOUND).pow(2).sum(1).mean()
                loss = task + lam * recon
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot_t += float(task.detach()) * len(idx)
            tot_r += float(recon.detach()) * len(idx)
        sched.step()
        history.append({"epoch": ep + 1, "task_loss": tot_t / len(env), "recon_loss": tot_r / len(env)})
        log(f"  codec epoch {ep + 1}/{epochs}: task {tot_t / len(env):.5f}, recon {tot_r / len(env):.4f}")
    codec.eval()
    return {"history": history, "recon_scale": scale.tolist()}


@torch.no_grad()
def cut_losses(net: MPNet, codec: nn.Module | None, split: PlanningSplit,
               spacing: float | None = None) -> dict[str, float]:
    """f's next-waypoint MSE (dropout off, workspace units / 20) and the embedding's reconstruction MSE
    through ``codec`` on a split's expert steps (None: the uncompressed embedding, both 0)."""
    if codec is None:
        return {"task_loss": 0.0, "recon_loss": 0.0}
    net.eval()
    codec.eval()
    e_env = embed(net.encoder, split.clouds)
    env, cur, goal, _ = (torch.as_tensor(a) for a in split.steps(spacing))
    e = e_env[env]
    e_hat = codec(e)
    y = net.planner(e, cur.float(), goal.float())
    y_hat = net.planner(e_hat, cur.float(), goal.float())
    return {"task_loss": float(((y_hat - y) / BOUND).pow(2).sum(1).mean()),
            "recon_loss": float((e_hat - e).pow(2).mean())}
