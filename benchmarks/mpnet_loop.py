"""Which planning loop scores the mpnet2d planners: a grid of the loop's settings on the **validation**
split (the test splits only report the chosen one), the same for every planner.

The stored MPNet planner is planned with its own and a shuffled code (a neighbour environment's), and
the blind planner of :mod:`.mpnet_targets` (no code at all) beside it, under every combination of

- the planner's dropout rate when planning (0.2: the rate it trained with; 0.5: MPNet's own rate),
- exploration noise on the replans' proposals (0, 1, 2 units),
- the shortcut of successful paths (off, or over points 1 unit apart).

The setting with the best validation success of MPNet with its own code is selected (ties: the lower
cost), and the check is that the recipe's loop is that setting.

    python -m tasknet_edge.benchmarks.mpnet_loop

It pre-trains MPNet if none is stored (``tasknet pretrain mpnet2d``).
"""

from __future__ import annotations

import argparse
import itertools
import os
import shlex
import sys
import time

DROPOUTS = (0.2, 0.5)
EXPLORE = (0.0, 1.0, 2.0)
SHORTCUT = (None, 1.0)


def grid(net, rec, split, log=print) -> list[dict]:
    """Every loop setting's validation figures for MPNet with its own and a shuffled code, and for the
    blind planner (noise 2 units)."""
    import numpy as np
    from tasknet_edge.benchmarks.mpnet_targets import blind_step

    from tasknet_edge.planning import train as T
    from tasknet_edge.planning.planner import Loop

    codes = T.probe_embeddings(T.embed(net.encoder, split.clouds))
    rows = []
    for p, ex, sc in itertools.product(DROPOUTS, EXPLORE, SHORTCUT):
        loop = Loop(**{**rec.loop_kwargs, "explore": ex, "shortcut": sc})
        step = T.planner_step(net.planner, p)
        row = {"plan_dropout": p, "explore": ex, "shortcut": sc}
        for k in ("own", "shuffled"):
            row[k] = T.probe_row(T.evaluate(step, codes[k].numpy(), split, loop=loop))
        row["blind"] = T.probe_row(T.evaluate(blind_step(2.0), np.zeros((len(split.clouds), 1)), split, loop=loop))
        rows.append(row)
        log(f"dropout {p}, explore {ex:g}, shortcut {sc}: " + ", ".join(
            f"{k} {100 * row[k]['success']:.1f}% (first {100 * row[k]['first_plan_success']:.1f}%, cost "
            f"{row[k]['cost_ratio']:.3f})" for k in ("own", "shuffled", "blind")))
    return rows


def selected(rows: list[dict]) -> dict:
    return max(rows, key=lambda r: (r["own"]["success"], -(r["own"]["cost_ratio"] or 9.9)))


def _text(r: dict) -> str:
    return (f"{100 * r['success']:.1f}% / {100 * r['first_plan_success']:.1f}% / "
            f"{r['cost_ratio']:.3f} / {r['mean_checks']:.0f} / {r['mean_replans']:.2f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch

    from tasknet_edge.bench.figures import DEFAULT_DIR, record
    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe

    torch.set_num_threads(1)
    c0 = time.process_time()
    try:
        rec = get_recipe("mpnet2d")
        rec.pretrain_task_net()
        net, _ = rec.load_task_net()
        splits, _ = rec.planning_data(log=lambda _m: None)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = grid(net, rec, splits["valid"])
    best = selected(rows)
    chosen = {"plan_dropout": rec.plan_dropout, "explore": rec.loop.explore, "shortcut": rec.loop.shortcut}
    ok = {k: best[k] for k in chosen} == chosen
    out = [(f"{'PASS' if ok else 'FAIL'}: the recipe's loop is the validation's best (MPNet, own code)",
            f"best: dropout {best['plan_dropout']}, explore {best['explore']:g}, shortcut {best['shortcut']}; "
            f"recipe: dropout {chosen['plan_dropout']}, explore {chosen['explore']:g}, shortcut {chosen['shortcut']}")]
    out += [(f"valid, dropout {r['plan_dropout']}, explore {r['explore']:g}, shortcut {r['shortcut']}: "
             "success / first plans / cost/expert / checks / replans, own | shuffled | blind",
             " | ".join(_text(r[k]) for k in ("own", "shuffled", "blind"))) for r in rows]
    for what, fig in out:
        print(f"{what}: {fig}")
    record("mpnet_loop", "python -m tasknet_edge.benchmarks.mpnet_loop " + shlex.join(
        sys.argv[1:] if argv is None else argv), out, out_dir=args.figures or DEFAULT_DIR,
        extra={"grid": rows, "selected": best, "recipe_loop": rec.loop_kwargs, "problems": len(splits["valid"]),
               "cpu_seconds_this_run": time.process_time() - c0, "load_average_end": list(os.getloadavg())})
    return 0


if __name__ == "__main__":
    sys.exit(main())
