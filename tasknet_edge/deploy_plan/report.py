"""The plan as a reader sees it: a table of every trained candidate (validation only; STUCK points as
failures), the frontier, the chosen point's line and test figures, and a plot of bytes on the wire against
validation score of every trained candidate, coloured by the estimated robot latency.  Written as plan.txt, frontier.csv,
frontier.png and plan.json.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from tasknet_edge.deploy_plan.constraints import format_rate
from tasknet_edge.store.artifacts import atomic_path, write_json, write_text

COLUMNS = ("rung", "steps", "cut", "z", "message", "int8_bytes", "entropy_bytes", "sent_as", "valid", "passes", "edgetpu_ms_estimate",
           "robot_cpu_ms", "ops_mapped", "train_seconds", "reused", "frontier")


def _valid(r: dict[str, Any], classification: bool) -> str:
    if r["stuck"] or r["valid_score"] is None:
        return "STUCK"
    return f"{100 * r['valid_score']:.2f}%" if classification else f"loss {-r['valid_score']:.4g}"


def _bytes_cells(r: dict[str, Any]) -> dict[str, str]:
    """Bytes per message as int8 frames and entropy-coded in blocks ('~' and 'est.': the estimate before
    training; 'meas.': measured on validation), and the encoding the feasibility test used."""
    e = r.get("entropy_bytes")
    coded = "-" if e is None else (f"{e:.2f} meas." if r["entropy_source"] == "measured" else f"~{e:.2f} est.")
    sent = "int8" if r.get("encoding", "int8") == "int8" else f"entropy/{r['block']}"
    return {"int8_bytes": str(r["message_bytes"]), "entropy_bytes": coded, "sent_as": sent}


def _cells(r: dict[str, Any], classification: bool, front: set[str]) -> dict[str, str]:
    check = r.get("check")
    return {"rung": str(r["rung"]), "steps": str(r["steps"]), "cut": r["cut"], "z": str(r["z"]),
            "message": r["message"], **_bytes_cells(r), "valid": _valid(r, classification),
            "passes": "yes" if r["passes"] else "no", "edgetpu_ms_estimate": f"~{r['edgetpu_ms_estimate']:.3f}",
            "robot_cpu_ms": f"{r['robot_cpu_ms']:.2f}",
            "ops_mapped": f"{check['ops_on_edgetpu']}/{check['ops_total']}" if check else "-",
            "train_seconds": f"{r['train_seconds']:.0f}", "reused": "yes" if r["reused"] else "",
            "frontier": "*" if r["label"] in front and r["rung"] == r.get("_deepest") else ""}


def _lines(result: dict[str, Any]) -> list[dict[str, str]]:
    deepest = max((r["rung"] for r in result["rows"]), default=0)
    front = set(result.get("frontier") or [])
    classification = result["task"] == "classification"
    return [_cells({**r, "_deepest": deepest}, classification, front) for r in result["rows"]]


def _si(n: float) -> str:
    return next((f"{n / d:.1f}{u}" for d, u in ((1e9, "G"), (1e6, "M"), (1e3, "k")) if n >= d), f"{n:.0f}")


def format_costing(rows: list[dict[str, Any]]) -> str:
    """The costing of every candidate (no training): what it costs the robot and the link, and why a
    dropped one is dropped."""
    out = []
    for r in rows:
        check = r.get("check")
        cost = (f"{_si(r['robot_macs']):>7} MACs  {r['robot_param_bytes_int8'] / 2**20:5.2f} MiB  "
                f"TPU ~{r['edgetpu_ms_estimate']:.3f} ms (est.)  CPU {r['robot_cpu_ms']:6.1f} ms"
                + (f"  mapped {check['ops_on_edgetpu']}/{check['ops_total']} (emulated)" if check else "")
                if "robot_macs" in r else "")
        why = "; ".join(x["text"] for x in r["reasons"]) or "feasible" + (
            f" ({r['encoding_note']})" if r.get("encoding_note") else "")
        b = _bytes_cells(r)
        out.append(f"{r['cut']:>6}  Z={r['z']:<4} {r['message']:<11} {b['int8_bytes']:>4} B int8  "
                   f"{b['entropy_bytes']:>10} entropy  {cost}  {why}")
    return "\n".join(out)


def format_table(result: dict[str, Any]) -> str:
    """Fixed-width table of the trained candidates (or, costed only, of the costing), then the outcome."""
    if result.get("cost_only"):
        return "\n".join([format_costing(result["costing_rows"]), "", *outcome_lines(result)])
    lines = _lines(result)
    head = ("rung", "steps", "cut", "Z", "message", "int8 B", "entropy B", "sent as", "valid", "passes", "TPU ms(est)", "CPU ms",
            "mapped (emul.)", "train s", "reused", "front")
    widths = [max(len(h), *(len(ln[k]) for ln in lines)) if lines else len(h) for h, k in zip(head, COLUMNS,
                                                                                               strict=True)]
    fmt = "  ".join(f"{{:>{w}}}" for w in widths)
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*(ln[k] for k in COLUMNS)) for ln in lines]
    return "\n".join([*out, "", *outcome_lines(result)])


def outcome_lines(result: dict[str, Any]) -> list[str]:
    """The chosen point (reason, test figures, export, reproduce) or the unmet constraint."""
    c = result["constraints"]
    f = result["f_valid_score"]
    head = f"link {format_rate(c['link_bps'])} at {c['rate_hz']:g} msg/s: at most {int(c['link_bps'] / (8 * c['rate_hz']))} B"
    if f is not None:
        head += (f"; f on validation {100 * f:.2f}%, allowed drop {c['max_drop']:g} pt"
                 if result["task"] == "classification" else f"; allowed validation task loss {c['max_drop']:g}")
    out = [head, f"{result['feasible']} of {result['candidates']} candidates feasible before training "
                 "(costing.json says why the rest are not)"]
    if result.get("stopped"):
        out.append(f"note: {result['stopped']}; the choice comes from the deepest rung reached")
    if "unmet" in result:
        return [*out, f"unmet: {result['unmet']['line']}"]
    if result.get("cost_only"):
        return [*out, "costed only (--cost-only): nothing trained"]
    ch = result["chosen"]
    out.append(f"chosen: {ch['reason']}")
    if ch.get("test_score") is not None and result["task"] == "classification":
        out.append(f"test (chosen point only): {100 * ch['test_score']:.2f}% (PyTorch, int8 message), f "
                   f"{100 * (ch.get('f_test_score') or 0):.2f}%")
    ex = ch.get("export")
    if ex:
        acc = ex.get("int8_test_accuracy")
        out.append(f"exported: {ex['dir']}: {ex['ops_on_edgetpu']}/{ex['ops_total']} ops mapped (emulated Edge TPU "
                   f"compiler, verdict {ex['edgetpu_verdict']})" + (f", deployed int8 test accuracy {100 * acc:.2f}%"
                                                                  f" on {ex['test_samples']} samples" if acc else ""))
    out.append(f"reproduce: {ch['reproduce']}")
    t = result.get("timing") or {}
    if t:
        out.append(f"training: {t['points']} points, {t['points_train_seconds']:.0f} s of point training, "
                   f"{t.get('points_train_cpu_seconds', 0.0):.0f} CPU s ({t['reused_points']} reused); the plan "
                   f"{t['wall_seconds']:.0f} s wall, {t['cpu_seconds']:.0f} CPU s")
    return out


def to_csv(result: dict[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for ln in _lines(result):
        w.writerow([ln[k] for k in COLUMNS])
    return buf.getvalue()


def plot(result: dict[str, Any], path: Path) -> Path:
    """frontier.png: bytes on the wire vs validation score of every trained candidate (larger, opaque
    markers: longer budgets), colour = the estimated robot latency; the accuracy budget, the link and the
    choice marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    deepest = max((r["rung"] for r in result["rows"]), default=0)
    rows = [r for r in result["rows"] if r["valid_score"] is not None and not r["stuck"]]
    classification = result["task"] == "classification"
    scale = 100 if classification else -1
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if rows:
        sc = ax.scatter([r["wire_bytes"] for r in rows], [scale * r["valid_score"] for r in rows],
                        c=[r["edgetpu_ms_estimate"] for r in rows], cmap="viridis",
                        s=[20 + 30 * r["rung"] for r in rows], alpha=[0.35 + 0.65 * r["rung"] / deepest for r in rows])
        fig.colorbar(sc, ax=ax, label="robot latency, Edge TPU ESTIMATE (ms)")
        for r in (r for r in rows if r["rung"] == deepest):
            ax.annotate(f"{r['cut']} {r['message'][:3]} {r['steps']} steps"
                        + (" (entropy)" if r["encoding"] == "entropy" else ""),
                        (r["wire_bytes"], scale * r["valid_score"]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
    if result["threshold"] is not None:
        ax.axhline(scale * result["threshold"], color="tab:red", ls="--", label="accuracy budget")
    ax.axvline(result["constraints"]["link_bps"] / (8 * result["constraints"]["rate_hz"]), color="tab:gray",
               ls=":", label="link at the message rate")
    ch = result.get("chosen")
    if ch:
        ax.scatter([ch["wire_bytes"]], [scale * ch["valid_score"]], marker="*", s=250, color="tab:red",
                   label="chosen")
    ax.set_xscale("log")
    ax.set_xlabel("bytes per message on the wire, as sent (int8 frames or entropy-coded blocks)")
    ax.set_ylabel("validation accuracy (%)" if classification else "validation task loss")
    ax.set_title(f"tasknet plan {result['recipe']}: every trained candidate (larger: longer budget)")
    ax.legend(fontsize="small", loc="lower right")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def write_outputs(result: dict[str, Any], out: Path) -> list[str]:
    """plan.json, plan.txt, frontier.csv, frontier.png in ``out``; returns their names."""
    out = Path(out)
    write_json(out / "plan.json", result)
    write_text(out / "plan.txt", format_table(result) + "\n")
    write_text(out / "frontier.csv", to_csv(result))
    plot(result, out / "frontier.png")
    return ["plan.json", "plan.txt", "frontier.csv", "frontier.png"]
