"""What a user would send instead, per recipe: ``tasknet bench codecs`` (JPEG, WebP and PNG of every
validation and test input, f's accuracy on the decoded image, beside a sweep's learned points), recorded as
README figures.  Each argument is ``RECIPE=SWEEP_DIR[:SCHEME]``: the recipe, the sweep whose points are
compared, and the scheme whose smallest point within 1 pp of uncompressed (on validation) is the headline
(default tasknet)::

    python -m tasknet_edge.benchmarks.codecs_bench mnist=runs/mnist-sweep \\
        terrain=runs/terrain-targets/5c-z16:task-aware

Writes ``--out``/<recipe>/codecs.{json,csv,png,txt} (reused settings are not coded again), copies each
table to ``docs/bench_codecs_<recipe>.txt`` and records the figures in docs/figures/codecs_bench.json.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import sys
from pathlib import Path
from typing import Any

from tasknet_edge.cli.main import main as cli

from tasknet_edge.bench.classical import classical_points
from tasknet_edge.bench.figures import record
from tasknet_edge.errors import UserError
from tasknet_edge.recipes import get_recipe
from tasknet_edge.store.artifacts import read_json


def parse_target(arg: str) -> tuple[str, str, str]:
    recipe, sep, rest = arg.partition("=")
    if not sep or not recipe or not rest:
        raise UserError(f"{arg!r}: give RECIPE=SWEEP_DIR[:SCHEME], e.g. mnist=runs/mnist-sweep")
    sweep, _, scheme = rest.partition(":")
    return recipe, sweep, scheme or "tasknet"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def _b(v: float) -> str:
    return f"{v:.0f}" if v >= 100 or float(v).is_integer() else f"{v:.1f}"


def figure_rows(res: dict[str, Any], label: str) -> list[tuple[str, str]]:
    """The headline of one ``codecs.json`` as README rows (test figures, choices made on validation)."""
    head = res["headline"]
    unc = res["uncompressed"]["test"]
    rows = [(f"{label}: raw input / PNG (lossless)",
             f"{_b(unc['bytes'])} B / " + next((f"{_b(r['test']['mean_bytes'])} B, {_pct(r['test']['accuracy'])}"
                                              for r in res["rows"] if r["format"] == "png"), "-")
             + f" (f on raw: {_pct(unc['accuracy'])})")]
    c = head["smallest_classical_within_tolerance"]
    rows.append((f"{label}: smallest JPEG/WebP/PNG within {100 * head['tolerance']:g} pp of uncompressed (valid)",
                 f"{c['label']}: {_b(c['test_bytes'])} B, {_pct(c['test_accuracy'])}" if c else "none reaches it"))
    tn = head["learned_point"]
    if tn is None:
        rows.append((f"{label}: {head['scheme']}'s smallest point within {100 * head['tolerance']:g} pp (valid)",
                     "none of the sweep's points reaches it"))
    else:
        for key, what in (("vs_within_tolerance", "vs that code"),
                          ("vs_same_accuracy", "vs the smallest code as accurate")):
            r = head[key]
            rows.append((f"{label}: {head['scheme']} {tn['label']} ({_b(tn['test_bytes'])} B, "
                         f"{_pct(tn['test_accuracy'])}) {what}",
                         f"{r['classical']} {_b(r['classical_test_bytes'])} B ({_pct(r['classical_test_accuracy'])}):"
                         f" **{r['ratio_payload']:.1f}x** fewer bytes ({r['ratio_framed']:.1f}x with "
                         f"{head['header_bytes']} B framing each)" if r else "no classical setting reaches it"))
    def vs(m: dict[str, Any]) -> str:
        return (f"{_b(m['test_bytes'])} B, {_pct(m['test_accuracy'])}; " + (
            f"{m['classical']} {_b(m['classical_test_bytes'])} B ({_pct(m['classical_test_accuracy'])}) is "
            f"as accurate on valid: **{m['ratio_payload']:.1f}x** the bytes" if m["classical"]
            else "no classical setting is as accurate on valid"))

    mine = [m for m in head["matches"] if m["family"].startswith(head["scheme"] + " ")]
    fixed = [m for m in mine if not m["family"].endswith("entropy-coded")]
    coded = [m for m in mine if m["family"].endswith("entropy-coded")]
    if fixed:  # the scheme's smallest message, whatever its accuracy
        m = min(fixed, key=lambda m: (m["test_bytes"], -m["test_accuracy"]))
        rows.append((f"{label}: {head['scheme']}'s smallest message, {m['family']} {m['label']}", vs(m)))
    if coded:  # entropy-coded in block frames: the smallest, and the best within the tolerance if any
        m = min(coded, key=lambda m: m["test_bytes"])
        rows.append((f"{label}: {m['family']} {m['label']} (block frames of 256, headers in)",
                     vs(m)))
    vae = [m for m in head["matches"] if m["family"].startswith("task-agnostic")]
    if vae:  # the paper's baseline at its largest message in the sweep
        m = max(vae, key=lambda m: m["test_bytes"])
        rows.append((f"{label}: {m['family']} {m['label']}", f"{_b(m['test_bytes'])} B, {_pct(m['test_accuracy'])}"))
    return rows


def plot_record(res: dict[str, Any]) -> dict[str, Any]:
    """The record's ``plot`` of one ``codecs.json`` (``make figures`` draws it to docs/): test accuracy against
    bytes per input, a series per family of classical codes and learned points."""
    groups: dict[str, list[list[Any]]] = {}
    for p in [*classical_points(res), *res["learned"]]:
        groups.setdefault(p["family"], []).append([p["test_bytes"], 100 * p["test_accuracy"], p["label"]])
    unc = res["uncompressed"]["test"]
    return {"file": f"docs/bench_codecs_{res['recipe']}.png",
            "title": f"{res['recipe']}: task accuracy against bytes per input",
            "xlabel": "bytes per input (test mean; files with headers, messages without framing)",
            "ylabel": f"{res['recipe']} test accuracy (%)",
            "series": [{"label": fam, "marker": "o", "line": len(pts) > 1, "points": sorted(pts)}
                       for fam, pts in groups.items()],
            "hlines": [{"y": round(100 * unc["accuracy"], 2), "label": f"uncompressed {100 * unc['accuracy']:.2f}%"}]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("targets", nargs="+", help="RECIPE=SWEEP_DIR[:SCHEME]")
    ap.add_argument("--out", default="runs/bench-codecs")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    ap.add_argument("--docs", default="docs", help="where the tables' copies go")
    ap.add_argument("--recorded", action="store_true",
                    help="record the figures from the codecs.json files already in --out (made by this command) "
                         "without coding anything again")
    args = ap.parse_args(argv)
    from click.testing import CliRunner
    try:
        targets = [parse_target(t) for t in args.targets]
        rows: list[tuple[str, str]] = []
        plots: list[dict[str, Any]] = []
        for recipe, sweep, scheme in targets:
            out = Path(args.out) / recipe
            if args.recorded:
                result = read_json(out / "codecs.json", "codecs result")
                rows += figure_rows(result, f"{get_recipe(recipe).display_name} codecs ({len(result['rows'])} settings)")
                plots.append(plot_record(result))
                continue
            res = CliRunner().invoke(cli, ["bench", "codecs", recipe, "--codecs", sweep, "--headline-scheme", scheme,
                                           "--threads", str(args.threads), "--out", str(out)],
                                     catch_exceptions=False)
            print(res.output, end="")
            if res.exit_code != 0:
                return res.exit_code
            shutil.copyfile(out / "codecs.txt", Path(args.docs) / f"bench_codecs_{recipe}.txt")
            result = read_json(out / "codecs.json", "codecs result")
            rows += figure_rows(result, f"{get_recipe(recipe).display_name} codecs ({len(result['rows'])} settings)")
            plots.append(plot_record(result))
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # one plot per record: the first recipe's (MNIST's, the README's picture)
    record("codecs_bench", "python -m tasknet_edge.benchmarks.codecs_bench " + shlex.join(args.targets), rows,
           out_dir=args.figures, extra={"plot": plots[0]} if plots else None)
    for w, f in rows:
        print(f"{w}: {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
