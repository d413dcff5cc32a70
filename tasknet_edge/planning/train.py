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
from .planner import MPNET_LOOP, Loop, metrics, plan_batch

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


def set_dropout(planner: nn.Module, rate: float | None) -> nn.Module:
    """The planner with every dropout at ``rate`` (None: as it is)."""
    if rate is not None:
        for m in planner.modules():
            if isinstance(m, nn.Dropout):
                m.p = float(rate)
    return planner


def planner_step(planner: nn.Module, dropout: float | None = None) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """The planner as the batched step function of :func:`.planner.plan_batch`, dropout on (MPNet) at
    ``dropout`` for its calls (None: the rate it was trained with; the module keeps its own rate)."""
    dropout_on(planner)
    layers = [m for m in planner.modules() if isinstance(m, nn.Dropout)]

    @torch.no_grad()
    def step(z: np.ndarray, cur: np.ndarray, goal: np.ndarray) -> np.ndarray:
        t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
        trained = [m.p for m in layers]
        try:
            set_dropout(planner, dropout)
            return planner(t(z), t(cur), t(goal)).numpy()
        finally:
            for m, p in zip(layers, trained, strict=True):
                m.p = p
    return step


def evaluate(step, z_env: np.ndarray, split: PlanningSplit, seed: int = 0, limit: int | None = None,
             loop: Loop = MPNET_LOOP) -> dict[str, float]:
    """Plan the split's problems (the first ``limit``) with per-environment embeddings ``z_env`` (E, Z')."""
    sp = split.head(limit) if limit else split
    torch.manual_seed(seed)  # the dropout samples
    t0 = time.process_time()
    r = plan_batch(step, np.asarray(z_env)[sp.env], sp.start, sp.goal, sp.lo[sp.env], sp.hi[sp.env], loop)
    return {**metrics(r, sp.cost), "plan_cpu_seconds": time.process_time() - t0}


CODES = ("own", "zero", "shuffled")


def probe_embeddings(e: torch.Tensor) -> dict[str, torch.Tensor]:
    """Each environment's own embedding (E, Z'), a zero one (no obstacle information) and a shuffled one
    (each environment with its neighbour's: "there are boxes", but not these)."""
    return {"own": e, "zero": torch.zeros_like(e), "shuffled": torch.roll(e, 1, 0)}


@torch.no_grad()
def next_waypoint_rms(planner: nn.Module, z_env: torch.Tensor, split: PlanningSplit,
                      spacing: float | None) -> float:
    """RMS distance (workspace units, dropout off) of the planner's next waypoint from the expert's over a
    split's expert steps, each environment planned with ``z_env`` (E, Z')."""
    planner.eval()
    env, cur, goal, nxt = (torch.as_tensor(a) for a in split.steps(spacing))
    pred = planner(z_env[env], cur.float(), goal.float())
    return float((pred - nxt.float()).pow(2).sum(1).mean().sqrt())


def probe_row(m: dict[str, Any]) -> dict[str, Any]:
    """The figures a code probe reports from :func:`evaluate`'s metrics."""
    return {"success": m["success_rate"], "first_plan_success": m["first_plan_success"], "cost_ratio": m["cost_ratio"],
            "mean_checks": m["mean_checks"], "mean_replans": m["mean_replans"]}


def code_probes(planner: nn.Module, e_env: torch.Tensor, split: PlanningSplit, spacing: float | None,
                seed: int = 0, limit: int | None = None, names: tuple[str, ...] = CODES, loop: Loop = MPNET_LOOP,
                dropout: float | None = None) -> dict[str, dict[str, float]]:
    """Whether the planner reads its obstacle code: next-waypoint RMS error, planning success, first-plan
    success, cost, collision checks and replans with the own, a zero and a shuffled embedding
    (:func:`probe_embeddings`; ``names`` a subset of them), planned by ``loop`` at dropout ``dropout``."""
    codes = {k: z for k, z in probe_embeddings(e_env).items() if k in names}
    rms = {k: next_waypoint_rms(planner, z, split, spacing) for k, z in codes.items()}
    step = planner_step(planner, dropout)  # dropout on again after the RMS probes
    return {k: {**probe_row(evaluate(step, z.numpy(), split, seed=seed, limit=limit, loop=loop)),
                "next_waypoint_rms": rms[k]} for k, z in codes.items()}


def selection_score(probe: dict[str, dict[str, float]]) -> float:
    """What selects the planner's epoch: validation success with its own code, final and first plans
    (first plans are what the network plans itself; replanning hides a planner that ignores the code)."""
    return probe["own"]["success"] + probe["own"]["first_plan_success"]


def step_weights(cur: torch.Tensor, goal: torch.Tensor, nxt: torch.Tensor, turn_weight: float) -> torch.Tensor:
    """Per expert step, 1 + ``turn_weight`` x (1 - cos) of the angle between the expert's move and the
    straight line to the goal, normalised to mean 1: most steps head straight for the goal, and only the
    turns (where the obstacles decide) need the code."""
    move, to_goal = nxt - cur, goal - cur
    cos = (move * to_goal).sum(1) / (move.norm(dim=1) * to_goal.norm(dim=1)).clamp_min(1e-9)
    w = 1.0 + turn_weight * (1.0 - cos.clamp(-1.0, 1.0))
    return w / w.mean()


def train_cae(encoder: nn.Module, clouds: torch.Tensor, *, width: float, epochs: int, lr: float,
              batch_size: int, gen: torch.Generator, log: Log) -> list[dict[str, Any]]:
    """MPNet's first stage alone: the contractive auto-encoder on clouds (N, 2800)."""
    dec = ObstacleDecoder(width)
    opt = torch.optim.Adam([*encoder.parameters(), *dec.parameters()], lr=lr)
    history: list[dict[str, Any]] = []
    for ep in range(epochs):
        encoder.train()
        tot = 0.0
        for idx in _batches(len(clouds), batch_size, gen):
            x = clouds[idx]
            loss = ((dec(encoder(x)) - x) / BOUND).pow(2).mean() + CAE_LAMBDA * contractive_penalty(encoder)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        history.append({"stage": "cae", "epoch": ep + 1, "loss": tot / len(clouds)})
        log(f"pretrain cae epoch {ep + 1}/{epochs}: loss {tot / len(clouds):.5f}")
    encoder.requires_grad_(False)
    return history


def _probe_text(p: dict[str, dict[str, float]]) -> str:
    return ", ".join(f"{k} {p[k]['success']:.3f} (first {p[k]['first_plan_success']:.3f}, rms "
                     f"{p[k]['next_waypoint_rms']:.2f})" for k in CODES)


def train_planner(net: MPNet, splits: dict[str, PlanningSplit], *, epochs: int, lr: float, batch_size: int,
                  spacing: float | None, turn_weight: float, gen: torch.Generator, seed: int, valid_limit: int,
                  log: Log, loop: Loop = MPNET_LOOP, plan_dropout: float | None = None
                  ) -> tuple[list[dict[str, Any]], int, int]:
    """MPNet's second stage on the frozen embeddings: weighted next-waypoint MSE over the expert steps, the
    learning rate annealed (cosine) over all ``epochs``; every epoch probed on the validation split and
    the best :func:`selection_score` kept.  Returns the history, the selected epoch and the number of
    training steps."""
    z_train = embed(net.encoder, splits["train"].clouds)
    z_valid = embed(net.encoder, splits["valid"].clouds)
    env, cur, goal, nxt = (torch.as_tensor(a) for a in splits["train"].steps(spacing))
    cur, goal, nxt = cur.float(), goal.float(), nxt.float()
    w = step_weights(cur, goal, nxt, turn_weight)
    opt = torch.optim.Adam(net.planner.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    best: tuple[float, int, dict[str, torch.Tensor]] | None = None
    history: list[dict[str, Any]] = []
    for ep in range(epochs):
        net.planner.train()
        tot = 0.0
        for idx in _batches(len(env), batch_size, gen):
            pred = net.planner(z_train[env[idx]], cur[idx], goal[idx])
            loss = (w[idx] * ((pred - nxt[idx]) / BOUND).pow(2).sum(1)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        sched.step()
        probe = code_probes(net.planner, z_valid, splits["valid"], spacing, seed=seed, limit=valid_limit, loop=loop,
                            dropout=plan_dropout)
        score = selection_score(probe)
        history.append({"stage": "planner", "epoch": ep + 1, "loss": tot / len(env), "valid": probe,
                        "selection_score": score})
        log(f"pretrain planner epoch {ep + 1}/{epochs}: loss {tot / len(env):.5f}; valid success with own / zero / "
            f"shuffled code: {_probe_text(probe)}")
        if best is None or score > best[0]:
            best = (score, ep + 1, {k: v.clone() for k, v in net.planner.state_dict().items()})
    assert best is not None
    net.planner.load_state_dict(best[2])
    return history, best[1], int(len(env))


def pretrain(splits: dict[str, PlanningSplit], cae_clouds: np.ndarray, *, encoder_width: float,
             planner_width: float, dropout: float, move_scale: float | None = None,
             cae_epochs: int, epochs: int, lr: float = 1e-3, batch_size: int = 128, seed: int = 0,
             spacing: float | None = None, turn_weight: float = 0.0, valid_limit: int | None = None,
             log: Log = print, loop: Loop = MPNET_LOOP, plan_dropout: float | None = None) -> tuple[MPNet, dict[str, Any]]:
    """Train MPNet (the auto-encoder alone, then the planner on the expert steps at most ``spacing`` long,
    :func:`train_planner`) and return it with its record."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = MPNet(encoder_width, planner_width, dropout, move_scale)
    t0 = time.process_time()
    clouds = torch.as_tensor(np.concatenate([cae_clouds, splits["train"].clouds]), dtype=torch.float32)
    history = train_cae(net.encoder, clouds.reshape(len(clouds), -1), width=encoder_width, epochs=cae_epochs,
                        lr=lr, batch_size=batch_size, gen=gen, log=log)
    cae_seconds = time.process_time() - t0
    t1 = time.process_time()
    planner_history, selected, samples = train_planner(net, splits, epochs=epochs, lr=lr, batch_size=batch_size,
                                              spacing=spacing, turn_weight=turn_weight, gen=gen, seed=seed,
                                              valid_limit=valid_limit, log=log, loop=loop,
                                              plan_dropout=plan_dropout)
    net.eval()
    return net, {"history": history + planner_history, "train_samples": samples,
                 "cae_clouds": int(len(clouds)), "cae_cpu_seconds": cae_seconds,
                 "planner_cpu_seconds": time.process_time() - t1, "selected_epoch": selected}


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
