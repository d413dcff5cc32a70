"""``tasknet plan``'s search against an exhaustive sweep of the same candidates at the same full budget.

For each allowed accuracy drop the plan runs its successive halving (smallest messages first, early stop);
the exhaustive sweep trains every feasible candidate at the full budget once, and its optimum for each drop
is the smallest message whose validation accuracy is within the drop (ties: the better accuracy).  Per drop:
whether the plan chose the optimum (or within 0.5 pt of its accuracy at the same size, or one Z step of it),
and the training seconds each needed (the sum of the points' own ``train_seconds``, a point resumed across
rungs counted once with all its parts, reused points counted at what they cost when trained -- so a later
drop's plan is charged in full for the points it shares with an earlier one) and the same sum of the
points' CPU seconds (each point's worker process: wall seconds on a shared machine measure the load as
much as the work), beside the CPU seconds and wall seconds of each phase and the load average.  The
exhaustive sweep and the plans train into separate folders: no point is shared between them.

    python -m tasknet_edge.benchmarks.plan_bench --out runs/plan-bench [--recipe mnist --limit 5000 ...]

Writes ``docs/figures/plan_bench.json``.  Needs the stored MNIST task net (``tasknet demo`` or ``tasknet
pretrain mnist``).  No emulated check and no export here: both are the same for the plan and the sweep.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from tasknet_edge.deploy_plan.constraints import Constraints, parse_link, parse_rate
from tasknet_edge.deploy_plan.costing import Candidate, candidates, cost, feasible
from tasknet_edge.deploy_plan.plan import Settings, cpu_seconds, f_valid_score, run_plan, rung_budgets
from tasknet_edge.deploy_plan.search import exhaustive, passes
from tasknet_edge.deploy_plan.trainer import SweepTrainer


def _args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recipe", default="mnist")
    ap.add_argument("--cuts", default="stage1")
    ap.add_argument("--z", default="1,2,3,4,8,16")
    ap.add_argument("--messages", default="scalar,categorical")
    ap.add_argument("--drops", default="1,3,6", help="Allowed accuracy drops (points), one plan each.")
    ap.add_argument("--link", default="960bit/s")
    ap.add_argument("--rate", default="10/s")
    ap.add_argument("--limit", type=int, default=10000)
    ap.add_argument("--test-limit", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=711, help="The full budget (optimizer steps).")
    ap.add_argument("--rungs", type=int, default=3)
    ap.add_argument("--eta", type=float, default=3.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="runs/plan-bench")
    ap.add_argument("--record", default=None, help="Figures directory (default docs/figures).")
    ap.add_argument("--phase", choices=("both", "exhaustive", "plan"), default="both",
                    help="exhaustive (plan): train the exhaustive sweep (the plans) only, so the two can run as "
                         "separate processes at the same time; a later run of both reuses their points.")
    return ap.parse_args(argv)


def verdict(plan: Candidate | None, best: Candidate | None, trained: dict, zs: list[int]) -> str:
    """'optimum', 'within 0.5 pt', 'one Z step', 'both unmet' or 'differs'."""
    if plan is None or best is None:
        return "both unmet" if plan is None and best is None else "differs"
    if plan == best:
        return "optimum"
    tp, tb = trained.get(plan), trained.get(best)
    if plan.message_bytes == best.message_bytes and tp and tb and abs(tp.score - tb.score) <= 0.005:
        return "within 0.5 pt"
    if plan.message == best.message and plan.cut == best.cut and abs(zs.index(plan.z) - zs.index(best.z)) == 1:
        return "one Z step"
    return "differs"


def _phase(fn) -> tuple[Any, dict[str, float]]:
    t, c = time.time(), cpu_seconds()
    res = fn()
    return res, {"wall_seconds": time.time() - t, "cpu_seconds": cpu_seconds() - c, "load_after": os.getloadavg()[0]}


def _plans(a, recipe, opts, drops: list[float], out: Path, log) -> list[dict[str, Any]]:
    from tasknet_edge.cli.lists import parse_int_list

    zs = parse_int_list(a.z)
    cuts = [None if c == "none" else c for c in a.cuts.split(",")]
    res = []
    for d in drops:
        c = Constraints(parse_link(a.link), parse_rate(a.rate), max_drop=d)
        s = Settings(cuts, zs, a.messages.split(","), a.rungs, a.eta, a.steps, check=False, export=False)
        r, t = _phase(lambda c=c, s=s: run_plan(recipe, c, s, out / "plan", opts, jobs=a.jobs, log=log))
        fresh = r["timing"]["reused_points"] < r["timing"]["points"]
        res.append({"drop": d, "result": r, "phase": _kept_phase(out / "plan" / f"phase-drop{d:g}.json", t, fresh)})
    return res


def _kept_phase(path: Path, phase: dict[str, Any], fresh: bool) -> dict[str, Any]:
    """A phase's wall and CPU seconds: this run's when it trained points (kept in ``path``), else those of the
    run that did (a rerun reuses its points and only charges their recorded seconds)."""
    from tasknet_edge.store.artifacts import write_json

    if fresh:
        write_json(path, phase)
        return phase
    try:
        return {**json.loads(path.read_text()), "reused_by_this_run": True}
    except (OSError, ValueError):
        return {**phase, "reused_by_this_run": True}


def _compare(plans: list[dict[str, Any]], trained: dict, trainer: SweepTrainer, f: float, zs: list[int],
             name: str) -> tuple[list[tuple[str, str]], list[dict[str, Any]]]:
    """Each drop's plan against the exhaustive optimum: the record's rows and the per-drop figures."""
    rows, per_drop = [], []
    for p in plans:
        r, d = p["result"], p["drop"]
        thr = f - d / 100
        best = min((c for c, t in trained.items() if passes(t, thr)),
                   key=lambda c: (c.message_bytes, -trained[c].score), default=None)
        chosen = r.get("chosen")
        plan_c = Candidate(chosen["z"], chosen["message"], None if chosen["cut"] == "none" else chosen["cut"]) \
            if chosen else None
        v = verdict(plan_c, best, trained, zs)
        t = r["timing"]
        ratio = t["points_train_seconds"] / max(1e-9, trainer.seconds())
        cpu_ratio = t["points_train_cpu_seconds"] / max(1e-9, trainer.cpu_seconds())
        per_drop.append({"drop": d, "plan_choice": plan_c.label if plan_c else None,
                         "exhaustive_optimum": best.label if best else None, "verdict": v,
                         "plan_train_seconds": t["points_train_seconds"],
                         "plan_train_cpu_seconds": t["points_train_cpu_seconds"], "plan_points": t["points"],
                         "rungs": r.get("rungs"), "plan_phase": p["phase"], "time_ratio": ratio,
                         "cpu_ratio": cpu_ratio})
        rows.append((f"{name} plan, max drop {d:g} pt: choice vs exhaustive optimum",
                     f"{v} ({plan_c.label if plan_c else 'unmet'}; optimum {best.label if best else 'unmet'}) at "
                     f"{100 * ratio:.0f}% of the exhaustive training seconds ({t['points_train_seconds']:.0f} s vs "
                     f"{trainer.seconds():.0f} s), {100 * cpu_ratio:.0f}% of its CPU seconds "
                     f"({t['points_train_cpu_seconds']:.0f} vs {trainer.cpu_seconds():.0f})"))
    return rows, per_drop


def run(argv: list[str] | None = None) -> dict[str, Any]:
    from tasknet_edge.cli.lists import parse_int_list

    from tasknet_edge.bench.figures import record
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.context import build_context
    from tasknet_edge.train.points import train_options

    a = _args(argv)
    out = Path(a.out)
    recipe = get_recipe(a.recipe)
    opts = train_options(recipe, steps=a.steps, limit=a.limit, test_limit=a.test_limit, progress=False)
    drops = [float(d) for d in a.drops.split(",")]
    log = print
    load0 = os.getloadavg()
    zs = parse_int_list(a.z)
    cands = candidates([None if c == "none" else c for c in a.cuts.split(",")], zs, a.messages.split(","))
    ok = feasible(cost(recipe, cands, Constraints(parse_link(a.link), parse_rate(a.rate)), log=log), cands)
    ctx = build_context(recipe, cut=None, opts=replace(opts, progress=False), log=lambda _m: None)
    f = f_valid_score(ctx)
    full = rung_budgets(opts, len(ctx.inputs["train"]), a.rungs, a.eta)[-1]
    if a.phase == "plan":
        plans = _plans(a, recipe, opts, drops, out, log)
        for p in plans:
            print(f"drop {p['drop']:g}: {(p['result'].get('chosen') or {}).get('label')}, {p['phase']}")
        return {"plans": [{"drop": p["drop"], "phase": p["phase"]} for p in plans]}
    # the exhaustive sweep first: its points are reused by a rerun of this benchmark (the plan's own are not
    # shared with it, so neither is charged less than it cost)
    trainer = SweepTrainer(recipe, out / "exhaustive", opts, lam=recipe.default_lam, full_steps=full, jobs=a.jobs,
                           log=log)
    try:
        ex, ex_phase = _phase(lambda: exhaustive(ok, full, trainer, -1.0))
    finally:
        trainer.close()
    reused = [t.reused for t in ex.rungs[0].trained.values()]
    ex_phase = _kept_phase(out / "exhaustive" / "phase.json", {**ex_phase, "trained_points": len(reused) - sum(reused)},
                           not all(reused))
    if a.phase == "exhaustive":
        print(f"exhaustive sweep of {len(ok)} candidates: {trainer.seconds():.0f} training seconds")
        return {"exhaustive_phase": ex_phase}
    plans = _plans(a, recipe, opts, drops, out, log)
    rows, per_drop = _compare(plans, ex.rungs[0].trained, trainer, f, zs, recipe.name)
    rows.insert(0, (f"{recipe.name} plan vs an exhaustive sweep of the same {len(ok)} candidates (drops "
                    f"{'/'.join(f'{d:g}' for d in drops)} pt)",
                    "; ".join(f"{p['verdict']} at {100 * p['time_ratio']:.0f}%" for p in per_drop)
                    + f" of its training seconds ({trainer.seconds():.0f} s; CPU "
                    + "/".join(f"{100 * p['cpu_ratio']:.0f}%" for p in per_drop)
                    + f" of {trainer.cpu_seconds():.0f} CPU s)"))
    extra = {"settings": vars(a), "f_valid": f, "full_steps": full, "feasible": [c.label for c in ok],
             "per_drop": per_drop, "exhaustive_phase": ex_phase, "load_before": load0,
             "exhaustive_train_seconds": trainer.seconds(), "exhaustive_train_cpu_seconds": trainer.cpu_seconds(),
             "exhaustive": {c.label: {"valid": t.score, "stuck": t.stuck, "train_seconds": t.train_seconds,
                                      "train_cpu_seconds": t.cpu_seconds} for c, t in ex.rungs[0].trained.items()}}
    cmd = "python -m tasknet_edge.benchmarks.plan_bench " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if v is not None and k not in ("record", "phase"))
    record("plan_bench", cmd, rows, out_dir=a.record, extra=extra)
    for w, fig in rows:
        print(f"{w}: {fig}")
    return extra


if __name__ == "__main__":
    run()
