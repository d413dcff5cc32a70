"""Which planning loop scores the mpnet2d planners: a grid of the loop's settings on the **validation**
split (the test splits only report the chosen one), the same for every planner.

The stored MPNet planner is planned with its own and a shuffled code (a neighbour environment's), and
the blind planner of :mod:`.mpnet_targets` (no code at all) beside it, under every combination of

- the planner's dropout rate when planning (0.2: the rate it trained with; 0.5: MPNet's own rate),
- exploration noise on the replans' proposals (0, 1, 2 units),
- the shortcut of successful paths (off, or over points 1 unit apart);

the setting with the best validation success of MPNet with its own code is kept (ties: the lower cost).
Then, at that setting, the cost stage (both ours, not MPNet's):

- K plans per problem, the shortest successful one kept (K = 1, 2, 4, 8),
- string pulling after the shortcut (off, or 10 rounds);

the smallest K whose own-code validation cost is within ``COST_TARGET`` of the expert's with success
not lower than K = 1's is kept (with it, the pulling setting of lower cost; if no K meets the target, the
lowest cost).  The check is that the recipe's loop is the setting both stages select.  Each row records
the planning CPU seconds of the own-code planner on the 400 validation problems.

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
SAMPLES = (1, 2, 4, 8)
PULL = (0, 10)
COST_TARGET = 1.02  # the issue's: path cost within 2% of the expert
KEYS = ("plan_dropout", "explore", "shortcut", "samples", "pull")


def _row(net, split, codes, setting: dict, loop_kwargs: dict, log) -> dict:
    """One setting's validation figures for MPNet with its own and a shuffled code, and for the blind
    planner (noise 2 units), all in the same loop."""
    import numpy as np
    from tasknet_edge.benchmarks.mpnet_targets import blind_step

    from tasknet_edge.planning import train as T
    from tasknet_edge.planning.planner import Loop

    loop = Loop(**{**loop_kwargs, **{k: v for k, v in setting.items() if k != "plan_dropout"}})
    step = T.planner_step(net.planner, setting["plan_dropout"])
    row = dict(setting)
    for k in ("own", "shuffled"):
        m = T.evaluate(step, codes[k].numpy(), split, loop=loop)
        row[k] = {**T.probe_row(m), "cost_ratio_p95": m["cost_ratio_p95"], "plan_cpu_seconds": m["plan_cpu_seconds"]}
    row["blind"] = T.probe_row(T.evaluate(blind_step(2.0), np.zeros((len(split.clouds), 1)), split, loop=loop))
    log(", ".join(f"{k} {v}" for k, v in setting.items()) + ": " + ", ".join(
        f"{k} {100 * row[k]['success']:.1f}% (first {100 * row[k]['first_plan_success']:.1f}%, cost "
        f"{row[k]['cost_ratio']:.4f})" for k in ("own", "shuffled", "blind"))
        + f"; own {row['own']['plan_cpu_seconds']:.1f} s of planning CPU")
    return row


def grid(net, rec, split, log=print) -> tuple[list[dict], list[dict]]:
    """Both stages (the module docstring): the loop grid at K = 1, then K and pulling at its best."""
    from tasknet_edge.planning import train as T

    codes = T.probe_embeddings(T.embed(net.encoder, split.clouds))
    base = {**rec.loop_kwargs, "samples": 1, "pull": 0}
    loops = [_row(net, split, codes, {"plan_dropout": p, "explore": ex, "shortcut": sc, "samples": 1, "pull": 0},
                  base, log) for p, ex, sc in itertools.product(DROPOUTS, EXPLORE, SHORTCUT)]
    best = selected(loops)
    costs = [_row(net, split, codes, {**{k: best[k] for k in KEYS[:3]}, "samples": k, "pull": pl}, base, log)
             for k, pl in itertools.product(SAMPLES, PULL)]
    return loops, costs


def selected(rows: list[dict]) -> dict:
    """The loop stage's choice: the best own-code success, ties the lower cost."""
    return max(rows, key=lambda r: (r["own"]["success"], -(r["own"]["cost_ratio"] or 9.9)))


def selected_cost(rows: list[dict]) -> dict:
    """The cost stage's choice: the smallest K meeting :data:`COST_TARGET` with success not below K = 1's
    (with it, the pulling of lower cost); none meeting it: the lowest cost."""
    floor = min(r["own"]["success"] for r in rows if r["samples"] == 1)
    meet = [r for r in rows if (r["own"]["cost_ratio"] or 9.9) <= COST_TARGET and r["own"]["success"] >= floor]
    if not meet:
        return min(rows, key=lambda r: r["own"]["cost_ratio"] or 9.9)
    return min(meet, key=lambda r: (r["samples"], r["own"]["cost_ratio"]))


def _text(r: dict) -> str:
    return (f"{100 * r['success']:.1f}% / {100 * r['first_plan_success']:.1f}% / "
            f"{r['cost_ratio']:.4f} / {r['mean_checks']:.0f} / {r['mean_replans']:.2f}")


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
    loops, costs = grid(net, rec, splits["valid"])
    best = selected_cost(costs)
    chosen = {"plan_dropout": rec.plan_dropout, **{k: getattr(rec.loop, k) for k in KEYS[1:]}}
    ok = {k: best[k] for k in chosen} == chosen
    words = lambda r: ", ".join(f"{k} {r[k]}" for k in KEYS)  # noqa: E731
    out = [(f"{'PASS' if ok else 'FAIL'}: the recipe's loop is the validation's selection (MPNet, own code)",
            f"selected: {words(best)}; recipe: {words(chosen)}")]
    out += [(f"valid, {words(r)}: success / first plans / cost/expert / checks / replans, own | shuffled | blind; "
             "own planning CPU s", " | ".join(_text(r[k]) for k in ("own", "shuffled", "blind"))
             + f"; {r['own']['plan_cpu_seconds']:.1f}") for r in loops + costs]
    for what, fig in out:
        print(f"{what}: {fig}")
    record("mpnet_loop", "python -m tasknet_edge.benchmarks.mpnet_loop " + shlex.join(
        sys.argv[1:] if argv is None else argv), out, out_dir=args.figures or DEFAULT_DIR,
        extra={"grid": loops, "cost_grid": costs, "selected": best, "cost_target": COST_TARGET, "recipe_loop": rec.loop_kwargs, "problems": len(splits["valid"]),
               "cpu_seconds_this_run": time.process_time() - c0, "load_average_end": list(os.getloadavg())})
    return 0


if __name__ == "__main__":
    sys.exit(main())
