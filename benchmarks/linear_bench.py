"""Section II-C / Theorem 1 in numbers: every scheme of the linear recipe over Z = 1 ... n.

Runs ``RECIPE.train_point`` (the same entry point as the training sweep) for tasknet, task-aware
(analytic Theorem 1 and gradient descent with lam = 0), task-agnostic (PCA), end-to-end and
uncompressed on the default problem (n = 6, m = 3, rank K = 3), prints a table, checks the
target figures and writes ``linear_bench.png`` and ``results.json`` to ``--out``.

    python benchmarks/linear_bench.py [--out /tmp/linear_bench] [--lam 0.1] [--method gd]

Exit status 1 when a target is missed:
  * analytic task loss at Z = rank K below 1e-10 (Theorem 1, first part);
  * gradient-descent task loss at Z = rank K below 1e-10 (lam = 0, random start);
  * task-aware's task loss at Z = rank K at least 1e6 times below PCA's;
  * at Z = rank K - 1 both the analytic optimum and GD stay above 1e-3 (Theorem 1, second part).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from tasknet_edge.bench.figures import record
from tasknet_edge.recipes.linear import RECIPE

ORDER = ("tasknet", "task-aware", "task-agnostic", "end-to-end", "uncompressed")
PLOT_FLOOR = 1e-32  # zero losses drawn here on the log axis


def run(lam: float, method: str, seed: int, max_iter: int) -> list[dict[str, Any]]:
    opts = {"method": method, "max_iter": max_iter}
    results = []
    for scheme in ORDER:
        zs = [None] if scheme == "uncompressed" else RECIPE.default_zs
        for z in zs:
            results.append(RECIPE.train_point(scheme, z, lam, None, None, seed, **opts))
    return results


def table(results: list[dict[str, Any]]) -> str:
    head = f"{'scheme':<14}{'Z':>3}{'task loss':>12}{'recon loss':>12}{'GD task':>11}{'iters':>7}  conv  opt gap"
    lines = [head, "-" * len(head)]
    for d in results:
        iters = d.get("iterations", d.get("gd_iterations"))
        conv = d.get("converged", d.get("gd_converged"))
        gap = d["train_objective"] - d["optimal_objective"] if "train_objective" in d else None
        gd_task = d.get("gd_task_loss")
        lines.append(f"{d['scheme']:<14}{d['z']:>3}{d['task_loss']:>12.3e}{d['recon_loss']:>12.3e}"
                     f"{'' if gd_task is None else f'{gd_task:.2e}':>11}{'' if iters is None else iters:>7}"
                     f"  {'' if conv is None else ('yes' if conv else 'NO'):<4}"
                     f"  {'' if gap is None else f'{gap:.1e}'}")
    return "\n".join(lines)


def targets(results: list[dict[str, Any]]) -> list[tuple[str, float, bool]]:
    r = results[0]["rank_K"]
    at = {(d["scheme"], d["z"]): d for d in results}
    ta, pca, below = at[("task-aware", r)], at[("task-agnostic", r)], at.get(("task-aware", r - 1))
    out = [
        (f"analytic task loss at Z = rank K = {r} (< 1e-10)", ta["task_loss"], ta["task_loss"] < 1e-10),
        (f"GD (lam = 0) task loss at Z = {r} (< 1e-10), {ta['gd_iterations']} iterations", ta["gd_task_loss"],
         ta["gd_task_loss"] < 1e-10),
        (f"PCA / task-aware task loss at Z = {r} (>= 1e6)", pca["task_loss"] / max(ta["task_loss"], 1e-300),
         pca["task_loss"] >= 1e6 * max(ta["task_loss"], ta["gd_task_loss"])),
    ]
    if below is not None:
        lo = min(below["task_loss"], below["gd_task_loss"])
        out.append((f"min(analytic, GD) task loss at Z = {r - 1} (> 1e-3: no zero below rank K)", lo, lo > 1e-3))
    return out


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"tasknet": ("tab:blue", "o", "-"), "task-aware": ("tab:orange", "s", "-"),
             "task-agnostic": ("tab:red", "^", "-"), "end-to-end": ("black", "x", "--"),
             "uncompressed": ("tab:green", "*", "")}
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4.2))
    for scheme in ORDER:
        pts = sorted((d for d in results if d["scheme"] == scheme), key=lambda d: d["z"])
        c, mk, ls = style[scheme]
        zs = [d["z"] for d in pts]
        label = scheme + (f" (lam={pts[0]['lam']:g})" if pts[0]["lam"] else "")
        if scheme == "task-aware":
            label += ", analytic"
        ax_t.plot(zs, [max(d["task_loss"], PLOT_FLOOR) for d in pts], ls or "none", color=c, marker=mk,
                  label=label, ms=9 if scheme == "uncompressed" else 6)
        ax_r.plot(zs, [d["recon_loss"] for d in pts], ls or "none", color=c, marker=mk, label=label,
                  ms=9 if scheme == "uncompressed" else 6)
        if scheme == "task-aware":
            ax_t.plot(zs, [max(d["gd_task_loss"], PLOT_FLOOR) for d in pts], ":", color=c, marker="+",
                      label="task-aware, gradient descent")
            ax_r.plot(zs, [d["gd_recon_loss"] for d in pts], ":", color=c, marker="+",
                      label="task-aware, gradient descent")
    r = results[0]["rank_K"]
    for ax in (ax_t, ax_r):
        ax.axvline(r, color="0.7", lw=0.8)
        ax.set_xlabel("Z (values sent)")
        ax.grid(alpha=0.3)
    ax_t.set_yscale("log")
    ax_t.set_ylabel(r"task loss $E\|Kx - KBAx\|^2$ (zero drawn at 1e-32)")
    ax_r.set_ylabel(r"reconstruction loss $E\|x - BAx\|^2$")
    ax_t.set_title(f"task loss (rank K = {r})")
    ax_r.set_title("reconstruction loss")
    ax_r.legend(fontsize=8)
    fig.suptitle(f"linear task-aware compression, n = {results[0]['n']}, m = {results[0]['m']}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/linear_bench"))
    ap.add_argument("--lam", type=float, default=RECIPE.default_lam, help="tasknet / end-to-end weight")
    ap.add_argument("--method", default="gd", choices=["gd", "scaled-gd", "als"], help="tasknet/task-aware solver")
    ap.add_argument("--seed", type=int, default=0, help="gradient-descent start")
    ap.add_argument("--max-iter", type=int, default=20_000)
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = run(args.lam, args.method, args.seed, args.max_iter)
    elapsed = time.perf_counter() - t0
    print(table(results))
    print(f"\n({elapsed:.1f} s; GD = steepest descent on the appendix's analytic gradients, exact line search, "
          f"random start; opt gap = training objective minus its closed-form global minimum)\n")
    checks = targets(results)
    for name, value, ok in checks:
        print(f"[{'PASS' if ok else 'FAIL'}] {name}: {value:.3e}")
    plot(results, args.out / "linear_bench.png")
    (args.out / "results.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(args).items()}, "seconds": elapsed,
         "targets": [{"name": n, "value": v, "pass": ok} for n, v, ok in checks], "results": results}, allow_nan=False, indent=1))
    print(f"\nwrote {args.out / 'linear_bench.png'} and {args.out / 'results.json'}")
    record("linear_bench", "python -m tasknet_edge.benchmarks.linear_bench",
           [(f"linear case: {n}", f"{v:.3e} ({'pass' if ok else 'FAIL'})") for n, v, ok in checks],
           out_dir=args.figures)
    return 0 if all(ok for _, _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
