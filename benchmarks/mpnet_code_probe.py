"""Does MPNet's planner read its obstacle code?  The cheap probes of the mpnet2d task network, recorded
before any codec is trained (a planner that ignores its code makes every codec comparison noise):

- the stored planner with its own, a **zero** and a **shuffled** embedding (each environment with its
  neighbour's) on the validation and test splits: success, first-plan success (before replanning) and the
  next-waypoint RMS error on the expert steps;
- two **blind** planners with no code at all (a step straight at the target plus Gaussian noise, in the
  same planning loop): what replanning alone achieves on these problems;
- whether the auto-encoder's code can be read at all: a small MLP trained to tell from (code, point)
  whether the point lies within 1 unit of a box, on the codes of N training environments, scored on the
  unseen ones against the code of a neighbour and the base rate (predicting free space everywhere).

    python -m tasknet_edge.benchmarks.mpnet_code_probe [--envs 600,3000]

It pre-trains MPNet if none is stored (``tasknet pretrain mpnet2d``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

SAMPLES_PER_ENV = 200
MARGIN = 1.0  # the occupancy probe's boxes, inflated: what a step of the planner must keep clear of


def occupancy_data(encoder, seeds, rng):
    """(code, point / 20) inputs and "within MARGIN of a box" labels for SAMPLES_PER_ENV uniform points
    in each simple-2D environment of ``seeds``."""
    import numpy as np
    import torch

    from tasknet_edge.planning import envs
    from tasknet_edge.planning import train as T
    from tasknet_edge.planning.geometry import points_collide

    env_list = [envs.simple2d(s) for s in seeds]
    z = T.embed(encoder, np.stack([e.cloud for e in env_list]))
    p = rng.uniform(-envs.BOUND, envs.BOUND, size=(len(env_list), SAMPLES_PER_ENV, 2))
    y = np.stack([points_collide(p[i], e.lo[None] - MARGIN, e.hi[None] + MARGIN) for i, e in enumerate(env_list)])
    return z, torch.as_tensor(p, dtype=torch.float32) / envs.BOUND, torch.as_tensor(y, dtype=torch.float32)


def _inputs(z, p):
    import torch

    return torch.cat([z[:, None].expand(-1, p.shape[1], -1), p], 2).reshape(-1, z.shape[1] + 2)


def occupancy_probe(encoder, n_envs: int, test_seeds, passes: int = 16_000, seed: int = 0) -> dict[str, float]:
    """Train the occupancy reader on ``n_envs`` training environments' codes (``passes`` x 200 samples in
    all, whatever ``n_envs``) and score it on the environments of ``test_seeds``."""
    import numpy as np
    import torch
    from torch import nn

    from tasknet_edge.planning.dataset import SEED_BASE

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    z, p, y = occupancy_data(encoder, range(SEED_BASE["train"], SEED_BASE["train"] + n_envs), rng)
    zt, pt, yt = occupancy_data(encoder, test_seeds, rng)
    net = nn.Sequential(nn.Linear(z.shape[1] + 2, 256), nn.PReLU(), nn.Linear(256, 256), nn.PReLU(), nn.Linear(256, 1))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x, t = _inputs(z, p), y.reshape(-1)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(max(1, passes * SAMPLES_PER_ENV // len(x))):
        perm = torch.randperm(len(x), generator=gen)
        for i in range(0, len(x), 256):
            idx = perm[i : i + 256]
            loss = nn.functional.binary_cross_entropy_with_logits(net(x[idx]).squeeze(1), t[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()

    @torch.no_grad()
    def acc(zz, pp, yy) -> float:
        return float(((net(_inputs(zz, pp)).squeeze(1) > 0).float() == yy.reshape(-1)).float().mean())

    return {"train_envs": n_envs, "train_accuracy": acc(z, p, y), "unseen_accuracy": acc(zt, pt, yt),
            "unseen_shuffled_code_accuracy": acc(torch.roll(zt, 1, 0), pt, yt),
            "unseen_free_everywhere_accuracy": float(1 - yt.mean())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", default="600,3000", help="training environments for the occupancy probe")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch
    from tasknet_edge.benchmarks.mpnet_targets import SPLITS, references

    from tasknet_edge.bench.figures import DEFAULT_DIR, record
    from tasknet_edge.errors import UserError
    from tasknet_edge.planning.dataset import SEED_BASE
    from tasknet_edge.planning.train import CODES
    from tasknet_edge.recipes import get_recipe

    torch.set_num_threads(1)
    c0 = time.process_time()
    try:
        envs_n = [int(v) for v in args.envs.split(",")]
        if not envs_n or min(envs_n) < 1:
            raise ValueError
    except ValueError:
        print(f"error: --envs takes positive integers separated by commas, got {args.envs!r}", file=sys.stderr)
        return 2
    try:
        rec = get_recipe("mpnet2d")
        info = rec.pretrain_task_net()
        net, _ = rec.load_task_net()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    refs, blind = references()
    unseen = range(SEED_BASE["unseen"], SEED_BASE["unseen"] + rec.planning.unseen_envs)
    occ = []
    for n in envs_n:
        occ.append(occupancy_probe(net.encoder, n, unseen))
        print(f"occupancy probe, {n} training environments: {occ[-1]}", flush=True)
    rows: list[tuple[str, str]] = []
    for s in ("valid", *SPLITS):
        r = refs[s]
        rows.append((f"{s}: success with own / zero / shuffled code (first plans)",
                     " / ".join(f"{100 * r[k]['success']:.1f}" for k in CODES) + "% ("
                     + " / ".join(f"{100 * r[k]['first_plan_success']:.1f}" for k in CODES) + "%)"))
        rows.append((f"{s}: collision checks / replans per problem with own / zero / shuffled code",
                     " / ".join(f"{r[k]['mean_checks']:.0f}" for k in CODES) + "; "
                     + " / ".join(f"{r[k]['mean_replans']:.2f}" for k in CODES)))
        rows.append((f"{s}: next-waypoint RMS with own / zero / shuffled code (units)",
                     " / ".join(f"{r[k]['next_waypoint_rms']:.3f}" for k in CODES)))
    for name, v in blind.items():
        rows.append((f"blind straight-line planner, noise {name.split('_')[-1]} units: success (first plans) "
                     + ", ".join(v), ", ".join(f"{100 * x['success']:.1f}% ({100 * x['first_plan_success']:.1f}%)"
                                               for x in v.values())))
    for o in occ:
        rows.append((f"code -> occupancy (within {MARGIN:g} of a box) reader trained on {o['train_envs']} environments: "
                     "accuracy train / unseen / unseen with a neighbour's code / free everywhere",
                     f"{100 * o['train_accuracy']:.1f} / {100 * o['unseen_accuracy']:.1f} / "
                     f"{100 * o['unseen_shuffled_code_accuracy']:.1f} / {100 * o['unseen_free_everywhere_accuracy']:.1f}%"))
    for what, fig in rows:
        print(f"{what}: {fig}")
    record("mpnet_code_probe", "python -m tasknet_edge.benchmarks.mpnet_code_probe "
           + shlex.join(sys.argv[1:] if argv is None else argv), rows,
           out_dir=args.figures or DEFAULT_DIR,
           extra={"references": refs, "blind": blind, "occupancy": occ, "task_model": {
               k: info.get(k) for k in ("valid", "seen", "unseen", "ood", "history", "selected_epoch", "cpu_seconds",
                                        "generation_cpu_seconds", "cae_cpu_seconds", "planner_cpu_seconds",
                                        "pretrain", "net", "planning")},
               "cpu_seconds_this_run": time.process_time() - c0, "load_average_end": list(os.getloadavg())})
    return 0


if __name__ == "__main__":
    sys.exit(main())
