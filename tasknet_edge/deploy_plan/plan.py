"""``tasknet plan``: the cut, the message size and kind for a robot, a link and an accuracy budget.

Cost every candidate with no training (:mod:`.costing`), drop the infeasible ones with their reasons,
train the rest by successive halving, smallest messages first (:mod:`.search`, :mod:`.trainer`), compare
with f on the validation split only, and report test figures for the chosen point only: the frontier, the
one-line reason, the chosen point exported (``tasknet export``) with its emulated Edge TPU check, and the
commands that reproduce it.  Constraints that cannot be met end with one line naming the binding one
(:data:`~tasknet_edge.errors.EXIT_UNMET`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tasknet_edge.codec.message import MESSAGES
from tasknet_edge.deploy_plan.choice import accuracy_line, binding_line, frontier, reason_line, row_of
from tasknet_edge.deploy_plan.constraints import Constraints
from tasknet_edge.deploy_plan.costing import (
    CheckCache,
    candidates,
    cost,
    encoding_note,
    feasible,
    link_reason,
)
from tasknet_edge.deploy_plan.search import Search, Trainer, budgets, passes, successive_halving
from tasknet_edge.deploy_plan.trainer import SCHEME, SweepTrainer, WireMeasured
from tasknet_edge.store.artifacts import write_json
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.restarts import chance_threshold

CHECK_SAMPLES = 200  # calibration inputs of the emulated check's int8 robot sides (as bench split --check)
DEFAULT_MESSAGES = MESSAGES  # every message kind


@dataclass
class Settings:
    """What the plan searches over and how: candidate cuts (None: the codec on the input), Z values and
    message kinds; ``rungs`` budgets growing by ``eta`` up to ``full_steps`` (None: the recipe's)."""

    cuts: list[str | None]
    zs: list[int]
    messages: list[str] = field(default_factory=lambda: list(DEFAULT_MESSAGES))
    rungs: int = 3
    eta: float = 3.0
    full_steps: int | None = None
    check: bool = True
    export: bool = True
    export_limit: int | None = None
    cost_only: bool = False  # stop after the costing: what is feasible, and why the rest is not


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (worker processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def f_valid_score(ctx) -> float:
    """f's own validation score on the split the points are judged on: accuracy, or 0 task loss (f against
    itself) for a regression."""
    import numpy as np

    if ctx.recipe.task != "classification":
        return 0.0
    return float(np.mean(np.asarray(ctx.targets["valid"]).argmax(1) == np.asarray(ctx.data.valid.y)))


def full_budget(opts: TrainOptions, n_train: int) -> int:
    """The recipe's training budget in optimizer steps (its ``steps``, or its epochs over the split)."""
    from tasknet_edge.train.budget import batches_per_epoch

    return opts.steps if opts.steps is not None else opts.epochs * batches_per_epoch(n_train, opts.batch_size)


def rung_budgets(opts: TrainOptions, n_train: int, rungs: int, eta: float) -> list[int]:
    """The rungs' budgets up to the full one; a short rung's steps count after the full budget's slow start
    (the reconstruction-only warm-up or the learning rate's ramp), where a codec from scratch is at chance."""
    from tasknet_edge.train.budget import slow_start

    full = full_budget(opts, n_train)
    return budgets(full, rungs, eta, slow_start(opts.warmup_steps, full))


def ledger_seconds(trainer: Trainer) -> dict[str, float]:
    """Training seconds of every point a trainer trained or reused (its ``ledger``, when it keeps one)."""
    ledger = getattr(trainer, "ledger", {})
    return {"points_train_seconds": sum(t.train_seconds for t in ledger.values()),
            "points_train_cpu_seconds": sum(t.cpu_seconds for t in ledger.values()),
            "trained_now_seconds": sum(t.train_seconds for t in ledger.values() if not t.reused),
            "reused_points": sum(t.reused for t in ledger.values()), "points": len(ledger)}


def _trained_rows(search: Search, costing: dict[str, Any], c: Constraints) -> list[dict[str, Any]]:
    """Every trained candidate's row; bytes measured after training replace the costing's estimate (and a
    point whose measured bytes break the link says so)."""
    rows = []
    for i, rung in enumerate(search.rungs):
        for cand, t in rung.trained.items():
            row = {**row_of(cand, costing), "rung": i + 1, "steps": t.steps, "valid_score": t.score,
                   "stuck": t.stuck, "train_seconds": t.train_seconds, "reused": t.reused,
                   "run_dir": t.run_dir, "passes": passes(t, search.threshold)}
            if t.wire is not None:
                row.update({k: v for k, v in t.wire.items() if k != "fits"})
                row["encoding_note"] = encoding_note(row, c)
                row["reasons"] = [x for x in row["reasons"] if x["constraint"] != "link"]
                row["reasons"] += [why] if (why := link_reason(row, c)) is not None else []
            rows.append(row)
    return rows


def reproduce(recipe, row: dict[str, Any], opts: TrainOptions, lam: float, out: Path) -> str:
    """The commands that train and export the chosen point again."""
    from tasknet_edge.train.points import point_name

    cut_name = None if row["cut"] == "none" else row["cut"]
    point = point_name(SCHEME, row["z"], lam, cut_name)
    where = out / "reproduce"
    cut = f" --cut {cut_name}" if cut_name else ""
    extra = "".join(f" --{k.replace('_', '-')} {getattr(opts, k)}" for k in ("limit", "test_limit", "data_dir")
                    if getattr(opts, k) is not None)
    seed = f" --seed {opts.seed}" if opts.seed else ""
    return (f"tasknet train {recipe.ref} --scheme {SCHEME} --z {row['z']}{cut} --message {row['message']} "
            f"--steps {row['steps']} --lam {lam:g}{extra}{seed} --out {where} && "
            f"tasknet export {where / point} --target edgetpu")


def run_plan(recipe, c: Constraints, s: Settings, out: Path, opts: TrainOptions, *, lam: float | None = None,
             jobs: int = 1, cluster=None, home: Path | None = None, trainer: Trainer | None = None,
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """The plan of the module docstring: writes costing.json to ``out``, trains points under ``out/points``
    (``trainer``: another :class:`~.search.Trainer` instead) and returns the plan (``unmet``: the binding
    line), which :func:`tasknet_edge.deploy_plan.report.write_outputs` writes."""
    from tasknet_edge.train.context import build_context

    t0, cpu0 = time.time(), cpu_seconds()
    lam = float(lam if lam is not None else getattr(recipe, "default_lam", 0.01))
    cands = candidates(s.cuts, s.zs, s.messages)
    log(f"plan {recipe.display_name}: {len(cands)} candidates ({len(s.cuts)} cut(s) x {len(s.zs)} Z x "
        f"{len(s.messages)} message kind(s))")
    costing, ok = cost_step(recipe, c, s, cands, out, opts, log)
    result: dict[str, Any] = {"recipe": recipe.ref, "constraints": c.to_dict(), "settings": asdict(s),
                              "task": recipe.task, "f_valid_score": None, "threshold": None, "lam": lam,
                              "scheme": SCHEME, "candidates": len(cands), "feasible": len(ok), "rows": [],
                              "frontier": []}
    if not ok:
        constraint, line = binding_line(costing, c)
        return {**result, "unmet": {"constraint": constraint, "line": line}}
    if s.cost_only:
        return {**result, "cost_only": True, "costing_rows": costing["rows"]}
    ctx = build_context(recipe, cut=None, opts=replace(opts, progress=False), home=home, log=lambda _m: None)
    classification = recipe.task == "classification"
    f_score = f_valid_score(ctx)
    threshold = f_score - c.max_drop / 100 if classification else -c.max_drop
    result.update(f_valid_score=f_score, threshold=threshold)
    steps = rung_budgets(opts, len(ctx.inputs["train"]), s.rungs, s.eta)
    own = trainer is None
    trainer = trainer or SweepTrainer(recipe, out, opts, lam=lam, full_steps=steps[-1], jobs=jobs, cluster=cluster,
                                      home=home, log=log)
    measured = WireMeasured(trainer, c, steps[-1], home=home)
    deadline = t0 + c.budget_s if c.budget_s else None
    try:
        search = successive_halving(ok, steps, measured, threshold, margin=f_score - threshold, eta=s.eta, log=log,
                                    deadline=deadline, floor=chance_threshold(recipe.num_classes)
                                    if classification else None)
    finally:
        if own:
            trainer.close()
    rows = _trained_rows(search, costing, c)
    deepest = [r for r in rows if r["rung"] == len(search.rungs)]
    result.update(rows=rows, frontier=[r["label"] for r in frontier(deepest)], budgets=steps,
                  stopped=search.stopped, passes=search.passes, rungs=[{"steps": r.steps, "trained": len(r.trained),
                                                  "skipped": len(r.skipped), "promoted": len(r.promoted)}
                                                 for r in search.rungs])
    result["timing"] = {**ledger_seconds(trainer), "wall_seconds": time.time() - t0, "cpu_seconds": cpu_seconds() - cpu0}
    if search.choice is None:
        result["unmet"] = {"constraint": "accuracy",
                           "line": accuracy_line(deepest, c, f_score, classification, search.rungs[-1].steps)}
        return result
    chosen = next(r for r in deepest if r["label"] == search.choice.label)
    m = search.rungs[-1].trained[search.choice].metrics
    result["chosen"] = {**chosen, "reason": reason_line(chosen, c, f_score, classification),
                        "test_score": m.get("test_accuracy") if classification else m.get("task_loss"),
                        "f_test_score": m.get("uncompressed_test_accuracy"),
                        "reproduce": reproduce(recipe, chosen, opts, lam, out)}
    if s.export:
        result["chosen"]["export"] = export_chosen(chosen, c, out, s.export_limit, log)
    return result


def cost_step(recipe, c: Constraints, s: Settings, cands: list, out: Path, opts: TrainOptions,
              log: Callable[[str], None]) -> tuple[dict[str, Any], list]:
    """Cost every candidate (no training, no task model: MACs and ops do not depend on the weights), write
    costing.json, say which cuts are dropped and why; returns the costing and the feasible candidates."""
    from tasknet_edge.bench.split import robot_check

    log("costing every candidate (no training)" + (", robot sides judged by the EMULATED Edge TPU compiler"
                                                    if s.check else ""))
    calib = recipe.load_data(opts.data_dir).valid.x[:CHECK_SAMPLES] if s.check else None
    costing = cost(recipe, cands, c, check=robot_check if s.check else None, calib_x=calib,
                   cache=CheckCache(out / "check-cache.json"), log=log)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "costing.json", costing)
    ok = feasible(costing, cands)
    for cut in costing["cuts"]:
        if cut["dropped_because"]:
            log(f"  cut {cut['cut']} dropped: {'; '.join(cut['dropped_because'])}")
    log(f"{len(ok)} of {len(cands)} candidates are feasible before training")
    return costing, ok


def export_chosen(row: dict[str, Any], c: Constraints, out: Path, limit: int | None,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """``tasknet export`` of the chosen point for the Edge TPU into ``out/export``; its test figures."""
    from tasknet_edge.check.facts import MIB
    from tasknet_edge.export.runs_export import export_run

    log(f"exporting {row['label']} for the Edge TPU (full-int8 TFLite + ONNX, emulated compiler check)")
    rep = export_run(row["run_dir"], target="edgetpu", out_dir=out / "export", limit=limit,
                     budget_mib=c.on_chip_bytes / MIB, log=None, progress=lambda m: log(f"  {m}"))
    keys = ("int8_test_accuracy", "float_test_accuracy", "int8_test_mse", "float_test_mse", "ops_on_edgetpu",
            "ops_total", "edgetpu_verdict", "robot_tflite_bytes", "test_samples", "on_chip_param_bytes",
            "off_chip_param_bytes")
    return {"dir": str(out / "export"), "emulated": True, **{k: rep.get(k) for k in keys}}
