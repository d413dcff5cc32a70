"""Sweep results for people and machines: a table on screen, results.csv/.json, and results.png
(task error and reconstruction loss against Z, a curve per scheme, the uncompressed reference dashed),
in the layout of the paper's figures."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from tasknet_edge.recipes.task_kinds import metric_columns, metric_of
from tasknet_edge.store.artifacts import atomic_path, write_json

COLUMNS = ["recipe", "data", "scheme", "z", "lam", "cut", "test_accuracy", "uncompressed_test_accuracy", "task_loss",
           "recon_loss", "payload_bytes", "payload_bytes_float32", "message", "train_seconds", "restarts",
           "recovered", "stuck"]
LAMBDA_SCHEMES = ("tasknet", "end-to-end")  # the schemes whose objective takes the user's lambda
COLORS = {"tasknet": "tab:orange", "task-aware": "tab:blue", "task-agnostic": "tab:red", "end-to-end": "black",
          "uncompressed": "tab:green"}


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
    return str(v)


def table(results: list[dict[str, Any]]) -> str:
    metric = metric_columns(results)  # the task's own columns: no "accuracy" where there is none
    cols = ["scheme", "z", "lam", "cut", *(k for k, _ in metric), "task_loss", "recon_loss", "payload_bytes",
            "message", "train_seconds", "restarts"]
    heads = ["scheme", "Z", "lambda", "cut", *(h for _, h in metric), "task loss", "recon MSE", "bytes", "message",
             "seconds", "restarts"]
    shown = sorted(results, key=_order)
    if results and not any(r["scheme"] == "uncompressed" for r in results):
        ref = next((r for r in results if r.get("uncompressed_test_accuracy") is not None), None)
        if ref is not None:  # f on the raw input, the reference every row is read against
            shown.append({"scheme": "uncompressed", "cut": ref.get("cut"),
                          "test_accuracy": ref["uncompressed_test_accuracy"], "message": "raw input"})

    def cell(r: dict[str, Any], c: str) -> str:
        if c == "test_accuracy" and r.get("stuck"):
            return f"STUCK {_fmt(r.get(c))}"
        if c == "train_seconds":
            return f"{r[c]:.0f}" if r.get(c) is not None else "-"
        if c == "lam" and r.get("scheme") not in LAMBDA_SCHEMES:
            return "-"  # lambda is fixed (task-aware: 0) or not part of the objective
        return _fmt(r.get(c))

    rows = [[cell(r, c) for c in cols] for r in shown]
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(heads)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(heads, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


def _label(r: dict[str, Any]) -> str:
    return f"{r['scheme']} Z={r.get('z')}" + (f" cut {r['cut']}" if r.get("cut") else "")


def stuck_summary(results: list[dict[str, Any]]) -> str | None:
    """One line naming the points still at chance after their restarts and what to try (None: none is)."""
    stuck = [r for r in sorted(results, key=_order) if r.get("stuck")]
    if not stuck:
        return None
    trained = [r for r in results if r.get("z") is not None]
    steps = min((r.get("steps") or 0) for r in stuck)
    lr = min(((r.get("attempts") or [{}])[0].get("lr") or 0.0) for r in stuck)
    which = "all" if len(stuck) == len(trained) else f"{len(stuck)} of {len(trained)}"
    return (f"{which} trained points STUCK at chance after their restarts ({', '.join(map(_label, stuck))}): "
            f"those rows are failures, not results; try more optimizer steps (--steps {max(2 * steps, 2000)}; they "
            f"had {steps}), a lower learning rate (--lr {lr / 10:g}), or a larger --z")


def _order(r: dict[str, Any]) -> tuple:
    return (list(COLORS).index(r["scheme"]) if r["scheme"] in COLORS else 99, r.get("lam") or 0,
            r.get("cut") or "", r.get("z") or 0)


def write_csv(path: Path, results: list[dict[str, Any]]) -> None:
    keys = [k for k, _ in metric_columns(results)]
    extra = [k for k in keys if k not in COLUMNS]
    accuracy = "test_accuracy" in keys or not keys  # a task loss alone: the columns as they always were
    cols = [c for c in COLUMNS if accuracy or c not in ("test_accuracy", "uncompressed_test_accuracy")]
    cols[cols.index("task_loss"):cols.index("task_loss")] = extra
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in sorted(results, key=_order):
        w.writerow({k: r.get(k) for k in cols})
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def plot(path: Path, results: list[dict[str, Any]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = metric_of(results)
    key = metric.plot_key
    classification = metric.as_error  # a rate: plotted as failures in percent
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in results:
        if r.get("z") is not None:
            groups.setdefault((r["scheme"], r.get("lam"), r.get("cut")), []).append(r)
    for (scheme, lam, cut), rs in sorted(groups.items(), key=lambda kv: _order(kv[1][0])):
        rs = sorted(rs, key=lambda r: r["z"])
        zs = [r["z"] for r in rs]
        # a rate of 100% stays on the log axis, at its floor
        task = [max(100 * (1 - r[key]), 1e-2) if classification else max(r[key], 1e-16) for r in rs]
        label = scheme + (f" (lambda={lam:g})" if scheme in LAMBDA_SCHEMES else "") + \
            (f" cut {cut}" if cut else "")
        kw = {"color": COLORS.get(scheme), "marker": "o", "label": label}
        ax1.plot(zs, task, **kw)
        ax2.plot(zs, [r["recon_loss"] for r in rs], **kw)
        for r, t in zip(rs, task, strict=True):
            if r.get("stuck"):  # a failure: crossed out and labelled, never read as a point of the curve
                ax1.plot([r["z"]], [t], marker="x", color="red", markersize=12, ls="none")
                ax1.annotate("STUCK", (r["z"], t), textcoords="offset points", xytext=(4, 4), color="red", fontsize=8)
    ref = [r for r in results if r["scheme"] == "uncompressed"]
    ref_val = (100 * (1 - ref[0][key]) if classification else ref[0][key]) if ref else None
    if ref_val is None and key == "test_accuracy":
        accs = [r.get("uncompressed_test_accuracy") for r in results if r.get("uncompressed_test_accuracy")]
        ref_val = 100 * (1 - accs[0]) if accs else None
    if ref_val is not None and (classification or ref_val > 0):
        ax1.axhline(ref_val, color=COLORS["uncompressed"], ls="--", label="uncompressed input")
    for ax in (ax1, ax2):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("bottleneck Z (int8 values = bytes per message)")
        ax.grid(alpha=0.3)
    ax1.set_ylabel(metric.plot_label)
    ax1.set_yscale("log")  # errors and losses span decades across Z
    ax2.set_ylabel("reconstruction MSE (per element)")
    ax1.set_title("task")
    ax2.set_title("reconstruction")
    ax1.legend(fontsize=8)
    fig.suptitle(title)
    # fixed margins: tight_layout measures every tick label of the log axes first, and a sweep writes a
    # plot each time it finishes
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.12, top=0.86, wspace=0.22)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def title(recipe, data_name: str | None) -> str:
    """"mnist", or "mnist on fashion-mnist" when the data is not the recipe's own name."""
    name = recipe.display_name
    return name if not data_name or data_name == name else f"{name} on {data_name}"


def write_results(out: Path, results: list[dict[str, Any]], recipe, summary: dict[str, Any] | None = None,
                  data_name: str | None = None) -> str:
    """Write results.csv, results.json and results.png into ``out``; return the table text."""
    out = Path(out)
    write_csv(out / "results.csv", results)
    summary = {**(summary or {}), "stuck_points": [_label(r) for r in sorted(results, key=_order) if r.get("stuck")]}
    write_json(out / "results.json", {"recipe": recipe.name, "recipe_ref": recipe.ref, "data": data_name,
                                      "title": title(recipe, data_name), "summary": summary,
                                      "points": [{k: v for k, v in r.items() if k not in ("history", "attempts")}
                                                 for r in results]})
    if results:
        plot(out / "results.png", results, f"{title(recipe, data_name)}: test task error and reconstruction vs Z")
    return table(results)
