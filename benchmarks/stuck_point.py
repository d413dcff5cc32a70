"""Why a codec point is stuck: where its errors go and what its message bytes do, measured.

For each trained run (on the validation split, where points are judged): f's class on the input against
f's class on the decoded message (confusion, so a codec that merges two classes shows as one large
off-diagonal cell), and per byte of the int8 message: how often it sits on the grid's ends (a saturated
tanh), how many of the 256 values it uses, and how far the class means lie apart along it relative to
their spread (a Fisher ratio, scalar bytes only: classes laid out along a line overlap where it is
small).

    python -m tasknet_edge.benchmarks.stuck_point RUN_DIR [RUN_DIR ...] [--split valid] [--out DIR]

Writes ``stuck_point.json`` (and prints a table) in ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tasknet_edge.store.artifacts import write_json


def analyse(run_dir: str | Path, split: str = "valid", batch: int = 1000) -> dict:
    """The figures above for one run (JSON-ready)."""
    import torch

    from tasknet_edge.codec.codec import to_message
    from tasknet_edge.store.runs import load_run

    run = load_run(run_dir)
    data = getattr(run.data, split)
    x = torch.as_tensor(data.x, dtype=torch.float32)
    msgs, f_in, f_out = [], [], []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb = x[i:i + batch]
            q = to_message(run.robot(xb), run.robot.message)
            msgs.append(q.numpy())
            f_in.append(run.task_model(xb).argmax(1).numpy())
            f_out.append(run.server(q).argmax(1).numpy())
    q, a, b = np.concatenate(msgs), np.concatenate(f_in), np.concatenate(f_out)
    k = int(max(a.max(), b.max())) + 1
    conf = np.zeros((k, k), np.int64)
    np.add.at(conf, (a, b), 1)
    off = conf.copy()
    np.fill_diagonal(off, 0)
    worst = [divmod(int(i), k) for i in np.argsort(off, axis=None)[::-1][:3]]  # (f on input, f on decoded)
    per_byte = []
    for j in range(q.shape[1]):
        v = q[:, j].astype(np.float64)
        means = np.array([v[a == c].mean() if np.any(a == c) else np.nan for c in range(k)])
        within = np.nanmean([v[a == c].var() for c in range(k) if np.any(a == c)])
        per_byte.append({"saturated_fraction": float(np.mean((q[:, j] == 127) | (q[:, j] == -128))),
                         "distinct_values": int(len(np.unique(q[:, j]))),
                         # a categorical byte is a code index, not a position on a line: no ratio
                         "fisher_ratio": float(np.nanvar(means) / within)
                         if within > 0 and run.robot.message == "scalar" else None})
    return {"run": str(run_dir), "scheme": run.config.get("scheme"), "z": run.config.get("z"),
            "message": run.robot.message, "split": split, "n": int(len(q)),
            "agreement_with_f": float(np.mean(a == b)),
            "distinct_messages": int(len(np.unique(q, axis=0))),
            "largest_confusions": [{"f_on_input": int(i), "f_on_decoded": int(j), "count": int(off[i, j])}
                                   for i, j in worst],
            "confusion": conf.tolist(), "bytes": per_byte}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--split", default="valid", choices=["valid", "test"])
    ap.add_argument("--out", default="runs/bench")
    args = ap.parse_args(argv)
    rows = [analyse(r, args.split) for r in args.runs]
    for r in rows:
        top = ", ".join(f"{c['f_on_input']}->{c['f_on_decoded']}: {c['count']}" for c in r["largest_confusions"])
        sat = "/".join(f"{b['saturated_fraction']:.0%}" for b in r["bytes"])
        fisher = "/".join(f"{b['fisher_ratio']:.2f}" if b["fisher_ratio"] is not None else "-" for b in r["bytes"])
        print(f"{r['run']}: {r['scheme']} Z={r['z']} {r['message']}, agreement with f {r['agreement_with_f']:.2%} "
              f"on {r['split']}; {r['distinct_messages']} distinct messages; largest confusions {top}; "
              f"saturated bytes {sat}; Fisher ratio per byte {fisher}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "stuck_point.json", rows)
    print(f"wrote {out / 'stuck_point.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
