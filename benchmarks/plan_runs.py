"""The figures of finished ``tasknet plan`` runs, recorded: for each run folder, the command it ran (from its
manifest), the chosen point and its one-line reason, the test figure of the chosen point against f's, the
exported pair's deployed int8 figure, f's validation score the plan compared with, every candidate trained at each rung it reached (validation score and the
bytes it would send: int8, and entropy-coded as estimated or measured), and the plan's own seconds.  It reads what ``tasknet plan`` wrote into
``--out`` (plan.json, manifest.json, export/export.json) and computes nothing itself.

    python -m tasknet_edge.benchmarks.plan_runs runs/plan-terrain4 runs/plan-entropy [--figures docs/figures]

Writes ``plan_runs.json``.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

from tasknet_edge.bench.figures import record
from tasknet_edge.deploy_plan.wire import bytes_text
from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import read_json


def rows_of(run: Path) -> list[tuple[str, str]]:
    """The record rows of one finished plan folder."""
    plan = read_json(run / "plan.json", "plan")
    chosen: dict[str, Any] | None = plan.get("chosen")
    if not chosen:
        raise UserError(f"{run} holds a plan that chose no point")
    argv = list(read_json(run / "manifest.json", "manifest")["config"]["argv"])
    if "--out" in argv:  # where it wrote is not part of what it planned
        del argv[argv.index("--out"):argv.index("--out") + 2]
    cmd = "tasknet " + " ".join(shlex.quote(a) for a in argv)
    what = f"tasknet plan {plan['recipe']} ({cmd})"
    rows = [(f"{what}: chosen", chosen["reason"]),
            (f"{what}: test, chosen point only", f"{100 * chosen['test_score']:.2f}% (f {100 * chosen['f_test_score']:.2f}%; "
                                                 f"f on validation {100 * plan['f_valid_score']:.2f}%)")]
    export = run / "export" / "export.json"
    if export.is_file():
        e = read_json(export, "export report")
        rows.append((f"{what}: exported", f"{e['ops_on_edgetpu']}/{e['ops_total']} ops mapped (emulated), deployed int8 "
                                          f"test {100 * e['int8_test_accuracy']:.2f}% on {e['test_samples']} samples"))
    for r in plan.get("rows", []):  # every candidate trained, at each rung it reached
        if r.get("valid_score") is None:
            continue
        coded = f" (entropy-coded it would be ~{r['entropy_bytes']:.2f} B, {r['entropy_source']})" \
            if r.get("entropy_bytes") is not None and r.get("encoding", "int8") == "int8" else ""
        rows.append((f"{what}: {r['label']}, rung {r['rung']} ({r['steps']} steps)",
                     f"valid {100 * r['valid_score']:.2f}%{' STUCK' if r.get('stuck') else ''}; sent as "
                     f"{bytes_text(r)}{coded}; {'passes' if r.get('passes') else 'does not pass'}"))
    t = plan["timing"]
    point_cpu = f", {t['points_train_cpu_seconds']:.0f} CPU s" if "points_train_cpu_seconds" in t else ""  # newer plans
    rows.append((f"{what}: the plan's cost", f"{t['points']} points trained ({t['reused_points']} reused), "
                                             f"{t['points_train_seconds']:.0f} s of point training{point_cpu}; "
                                             f"the plan {t['cpu_seconds']:.0f} CPU s, {t['wall_seconds']:.0f} s wall"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="folders a `tasknet plan --out` wrote")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    rows = [row for run in args.runs for row in rows_of(run)]
    cmd = "python -m tasknet_edge.benchmarks.plan_runs " + " ".join(str(r) for r in args.runs)
    print(record("plan_runs", cmd, rows, out_dir=args.figures))
    for what, fig in rows:
        print(f"{what}: {fig}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
