"""Bytes per message on the wire, counted from real frames: int8, categorical and entropy-coded payloads.

For every trained point given (run directories, or sweep directories holding them) the messages of the
whole validation and test splits are made as training sends them (the PyTorch robot side, int8 bytes),
then framed as the link frames them (:mod:`tasknet_edge.link.frame`) in batches of ``--batch`` messages:

- ``int8``/``categorical``: the Z bytes as they are (a batch frame of fixed-length payloads);
- ``entropy``: one range-coded block per frame under the point's prior table (fitted on the training
  split, :func:`tasknet_edge.codec.message.code_block`), in a block frame.

Every frame is parsed and decoded again and must give back exactly the messages sent (else the benchmark
fails); the accuracy is that of the server side on the decoded messages.  Bytes per message = all frame
bytes / messages.  Selection is on the validation split (the smallest entropy-coded bytes within 1.0 pt of
the uncompressed validation accuracy); the test split is only reported.

    python -m tasknet_edge.benchmarks.entropy_bench runs/entropy/rate0 runs/entropy/rate0.01 ...

Writes ``--out``/entropy.json and entropy.png (accuracy vs bytes per message, log x) and records the
figures in docs/figures/entropy_bench.json, the MNIST record with its bytes target (<= 0.6 B at <= 1 pt);
the runs of another recipe (all around one task model) record their curve in entropy_bench_<recipe>.json:

    python -m tasknet_edge.benchmarks.entropy_bench runs/terrain-targets-aug/5c-z16 \
        runs/terrain-targets-aug/z128/task-aware_z128_lam0_cut5c --out runs/entropy-terrain
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from tasknet_edge.bench.figures import record
from tasknet_edge.bench.wire_bytes import measure_point
from tasknet_edge.codec.message import kind
from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import write_json

TARGET_BYTES = 0.6
TARGET_PP = 1.0


def _runs(paths: list[str]) -> list[Path]:
    """Trained run directories among ``paths`` and their subdirectories (sorted, each once)."""
    out: list[Path] = []
    for p in map(Path, paths):
        cands = [p] if (p / "metrics.json").is_file() else sorted(d for d in p.glob("*") if (d / "codec.pt").is_file())
        if not cands:
            raise UserError(f"{str(p)!r} holds no trained run (no codec.pt); train one with 'tasknet train'")
        out += [c for c in cands if c not in out and (c / "codec.pt").is_file()]
    return out


def plot(points: list[dict[str, Any]], batch: int, path: Path, targeted: bool = True) -> None:
    """Accuracy vs bytes per message (frames included), one series per payload, log x; the points are
    named by scheme too when they are of several."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    series = {"int8 (scalar bytes)": [], "categorical bytes": [], "entropy-coded": []}
    for p in points:
        t = p["splits"]["test"]
        raw = "categorical bytes" if kind(p["message"]).learned_codes else "int8 (scalar bytes)"
        series[raw].append((t["bytes_per_message"]["int8"][str(batch)], 100 * t["accuracy"], p))
        series["entropy-coded"].append((t["bytes_per_message"]["entropy"][str(batch)], 100 * t["accuracy"], p))
    schemes = {p.get("scheme") for p in points}
    for (name, pts), mark in zip(series.items(), ("s", "^", "o"), strict=True):
        if pts:
            ax.scatter([b for b, _, _ in pts], [a for _, a, _ in pts], marker=mark, label=name)
        if name != "entropy-coded":  # one label per point: its raw twin sits beside it
            continue
        for b, a, p in pts:
            label = (f"{p.get('scheme')} " if len(schemes) > 1 else "") + f"Z={p['z']}"
            ax.annotate(label + (f", r={p['rate_weight']:g}" if p["rate_weight"] else ""), (b, a),
                        fontsize=7, xytext=(3, 3), textcoords="offset points")
    unc = 100 * points[0]["uncompressed"]["test"]
    ax.axhline(unc, ls="--", c="k", lw=1, label=f"uncompressed {unc:.2f}%")
    ax.axhline(unc - TARGET_PP, ls=":", c="gray", lw=1, label=f"{TARGET_PP:g} pt below")
    if targeted:
        ax.axvline(TARGET_BYTES, ls=":", c="r", lw=1, label=f"{TARGET_BYTES} B")
    ax.set_xscale("log")
    ax.set_xlabel(f"bytes per message on the wire (frames of {batch} messages, headers included)")
    ax.set_ylabel(f"{points[0]['recipe']} test accuracy (%)")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_record(points: list[dict[str, Any]], batch: str, targeted: bool = True) -> dict[str, Any]:
    """The record's ``plot`` (``make figures`` draws it to docs/): test accuracy against bytes per message in
    frames of ``batch``, as sent (int8 or categorical bytes) and entropy-coded."""
    sent, coded = [], []
    for p in points:
        t = p["splits"]["test"]
        label = f"{p.get('scheme') or 'tasknet'} Z={p['z']}" + (f", rate weight {p['rate_weight']:g}"
                                                                if p["rate_weight"] else "")
        sent.append([t["bytes_per_message"]["int8"][batch], 100 * t["accuracy"], label])
        coded.append([t["bytes_per_message"]["entropy"][batch], 100 * t["accuracy"], label])
    recipe = points[0]["recipe"]
    spec = {"file": f"docs/entropy_bench_{recipe}.png", "title": f"{recipe}: bytes per message, as sent and "
            "entropy-coded", "xlabel": f"bytes per message on the wire (frames of {batch} messages, headers included)",
            "ylabel": f"{recipe} test accuracy (%)",
            "series": [{"label": "as sent (int8 or categorical bytes)", "marker": "^", "points": sent},
                       {"label": "entropy-coded", "marker": "o", "annotate": True, "points": coded}],
            "hlines": [{"y": round(100 * points[0]["uncompressed"]["test"], 2),
                        "label": f"uncompressed {100 * points[0]['uncompressed']['test']:.2f}%"}]}
    if targeted:
        spec["vlines"] = [{"x": TARGET_BYTES, "label": f"target {TARGET_BYTES} B"}]
    return spec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run directories or sweep directories")
    ap.add_argument("--batch", default="1,8,64,256", help="messages per frame (comma-separated); the last is the headline")
    ap.add_argument("--out", default="runs/entropy-bench")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    try:
        batches = [int(b) for b in args.batch.split(",")]
    except ValueError:
        raise UserError(f"--batch must be comma-separated integers, got {args.batch!r}") from None
    if not all(1 <= b <= 256 for b in batches):
        raise UserError(f"--batch values must be in 1..256, got {args.batch!r}")
    t0 = time.time()
    seen: dict[str, dict[str, float]] = {}
    points = [measure_point(r, batches, uncompressed=seen) for r in _runs(args.runs)]
    if len(seen) > 1:
        raise UserError("the runs were trained around different task models; give one task model's runs")
    name = points[0]["recipe"]
    # The bytes target is MNIST's (a 10-class decision, log2(10) bits); other recipes report their curve
    targeted = name == "mnist"
    head = str(batches[-1])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    unc_v, unc_t = points[0]["uncompressed"]["valid"], points[0]["uncompressed"]["test"]
    print(f"uncompressed: valid {100 * unc_v:.2f}%, test {100 * unc_t:.2f}%")
    print(f"{'point':<34} {'valid':>7} {'test':>7} {'ideal b':>7}  int8 B/msg @{batches}  entropy B/msg @{batches}")
    for p in points:
        v, t = p["splits"]["valid"], p["splits"]["test"]
        print(f"{Path(p['run']).parent.name + '/' + Path(p['run']).name:<34} {100 * v['accuracy']:6.2f}% "
              f"{100 * t['accuracy']:6.2f}% {t['ideal_bits_per_message']:7.2f}  "
              + " ".join(f"{t['bytes_per_message']['int8'][str(b)]:.3f}" for b in batches) + "  "
              + " ".join(f"{t['bytes_per_message']['entropy'][str(b)]:.3f}" for b in batches))
    ok = [p for p in points if p["splits"]["valid"]["accuracy"] >= unc_v - TARGET_PP / 100]
    chosen = min(ok, key=lambda p: p["splits"]["valid"]["bytes_per_message"]["entropy"][head]) if ok else None
    write_json(out / "entropy.json", {"points": points, "batches": batches, "chosen": chosen and chosen["run"],
                                      "seconds": time.time() - t0})
    plot(points, batches[-1], out / "entropy.png", targeted)
    rows = []
    for p in sorted(points, key=lambda p: p["splits"]["test"]["bytes_per_message"]["entropy"][head]):
        t = p["splits"]["test"]
        cut = f" cut {p['cut']}" if p.get("cut") else ""
        rows.append((f"{name} {p.get('scheme') or 'tasknet'} Z={p['z']}{cut} {p['message']}, rate weight "
                     f"{p['rate_weight']:g}, {p['epochs']} epochs: "
                     f"test accuracy; "
                     f"B/message in frames of {head} as int8 / entropy-coded (ideal)",
                     f"{100 * t['accuracy']:.2f}%; {t['bytes_per_message']['int8'][head]:.3f} / "
                     f"{t['bytes_per_message']['entropy'][head]:.3f} ({t['ideal_bits_per_message'] / 8:.3f})"))
    if chosen is not None:
        t = chosen["splits"]["test"]
        met = t["bytes_per_message"]["entropy"][head] <= TARGET_BYTES and unc_t - t["accuracy"] <= TARGET_PP / 100
        verdict = (f"{chosen.get('scheme') or 'tasknet'} Z={chosen['z']} rate {chosen['rate_weight']:g}: "
                   f"{t['bytes_per_message']['entropy'][head]:.3f} B at {100 * t['accuracy']:.2f}% "
                   f"({100 * (unc_t - t['accuracy']):+.2f} pt)"
                   + (f"; target {'met' if met else 'NOT met'}" if targeted else ""))
    else:
        met, verdict = False, f"no point within {TARGET_PP:g} pt on validation" + ("; target NOT met" if targeted else "")
    print(f"\nchosen on validation: {verdict}")
    rows.append((f"{name} entropy-coded, smallest chosen on valid (<= {TARGET_PP:g} pt below uncompressed "
                 f"{100 * unc_t:.2f}%)" + (f", target <= {TARGET_BYTES} B/message" if targeted else ""), verdict))
    bench = "entropy_bench" if targeted else f"entropy_bench_{name}"
    record(bench, "python -m tasknet_edge.benchmarks.entropy_bench " + " ".join(args.runs), rows,
           out_dir=args.figures, extra={"plot": plot_record(points, head, targeted)})
    print(f"wrote {out / 'entropy.json'}, {out / 'entropy.png'} ({time.time() - t0:.0f} s)")
    return 0 if met or not targeted else 1


if __name__ == "__main__":
    raise SystemExit(main())
