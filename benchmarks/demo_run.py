"""The demo as a newcomer runs it (``make demo`` runs ``tasknet demo``), timed, with its figures recorded:
each tasknet and task-agnostic row, the deployed Z = 3 pair, the emulated Edge TPU check, the wall and CPU
seconds of the whole command and the load beside them.

    python -m tasknet_edge.benchmarks.demo_run [--out runs/demo-bench] [--home DIR] [--figures docs/figures]

``--home``: the TASKNET_HOME it runs with (default: a fresh folder under ``--out``, so the task model is
adopted and every cache made, as on a first run).  Writes ``demo.json``.  ``--again`` records an earlier
run under ``--out`` again from its files (its wall and CPU seconds and loads from the record it wrote).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

FULL_BUDGET = {1: 0.9861, 3: 0.9867}  # the recipe's full-budget sweep (docs/figures/mnist_sweep.json)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/demo-bench", help="the demo's output folder (replaced)")
    ap.add_argument("--home", default=None, help="TASKNET_HOME (default: a fresh one under --out)")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    ap.add_argument("--again", action="store_true", help="record the run under --out again, without running it")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    home = Path(args.home).resolve() if args.home else out / "home"
    if args.again:
        from tasknet_edge.bench.figures import DEFAULT_DIR

        old = json.loads((Path(args.figures or DEFAULT_DIR) / "demo.json").read_text())
        return summarise(out / "demo", home, old["seconds"], old["cpu_seconds"], tuple(old["load_1min"]),
                         args.figures, (old["measured"], old["machine"]))
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    env = {**os.environ, "TASKNET_HOME": str(home)}
    demo = out / "demo"
    load0, t0 = os.getloadavg()[0], time.time()
    with open(out / "demo.log", "w") as log:
        rc = subprocess.call([str(Path(sys.executable).parent / "tasknet"), "demo", "--out", str(demo)], env=env,
                             stdout=log, stderr=subprocess.STDOUT)
    wall = time.time() - t0
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu, load1 = r.ru_utime + r.ru_stime, os.getloadavg()[0]
    if rc != 0:
        print(f"error: tasknet demo exited {rc}; see {out / 'demo.log'}", file=sys.stderr)
        return 1
    return summarise(demo, home, wall, cpu, (load0, load1), args.figures)


def printed(demo: Path, home: Path) -> dict:
    """What the demo prints, as it printed it: the task model's accuracies, each point's table row and the
    exported pair's parity (README's "What the demo does and prints" quotes these)."""
    points = json.loads((demo / "results.json").read_text())["points"]
    rep = json.loads((demo / "tasknet_z3_lam0.01" / "export_edgetpu" / "export.json").read_text())
    task_model = json.loads(next((home / "models" / "mnist").glob("*/task_model.json")).read_text())
    keys = ("scheme", "z", "test_accuracy", "task_loss", "recon_loss", "payload_bytes", "message",
            "train_seconds", "restarts")
    agree = rep["message_agreement"]
    return {"task_model": {k: task_model[k] for k in ("valid_accuracy", "test_accuracy")},
            "table": [{k: p[k] for k in keys} for p in points],
            "export": {"param_bytes": rep["param_bytes"], "on_chip_budget_bytes": rep["on_chip_budget_bytes"],
                       "bytes_equal": agree["exact_fraction"], "samples_entirely_equal": agree["samples_all_exact_fraction"],
                       "values": agree["values"], "test_samples": rep["test_samples"],
                       "int8_test_accuracy": rep["int8_test_accuracy"], "float_test_accuracy": rep["float_test_accuracy"]}}


def summarise(demo: Path, home: Path, wall: float, cpu: float, loads: tuple[float, float], figures: str | None,
              measured: tuple[str, str] | None = None) -> int:
    """The record of one demo run; exit 0 when its tasknet rows are within 2 pt of the full budget's and the
    run took under 5 minutes."""
    from tasknet_edge.bench.figures import record

    points = json.loads((demo / "results.json").read_text())["points"]
    acc = {(p["scheme"], p["z"]): p["test_accuracy"] for p in points}
    rep = json.loads((demo / "tasknet_z3_lam0.01" / "export_edgetpu" / "export.json").read_text())
    unc = points[0]["uncompressed_test_accuracy"]  # f on the raw input (the table's reference row)

    def pct(x: float) -> str:
        return f"{100 * x:.2f}%"

    rows = [
        ("demo: tasknet Z=1 / Z=3, 2 epochs, test accuracy",
         f"{pct(acc['tasknet', 1])} / {pct(acc['tasknet', 3])} (uncompressed {pct(unc)})"),
        ("demo: task-agnostic VAE Z=1 / Z=3, 2 epochs, test accuracy",
         f"{pct(acc['task-agnostic', 1])} / {pct(acc['task-agnostic', 3])}"),
        ("demo: tasknet Z=3 deployed (int8 robot.tflite -> bytes -> server.onnx) vs PyTorch",
         f"{pct(rep['int8_test_accuracy'])} vs {pct(rep['float_test_accuracy'])}"),
        ("demo: tasknet Z=3 robot side, emulated Edge TPU check", f"{rep['ops_on_edgetpu']}/{rep['ops_total']} ops mapped"),
        ("demo: the whole command, shared machine", f"{wall:.0f} s, {cpu:.0f} CPU s (load {loads[0]:.1f}-{loads[1]:.1f})"),
    ]
    targets = {f"tasknet Z={z} within 2 pt of the full budget ({pct(full)})": full - acc["tasknet", z] <= 0.02
               for z, full in FULL_BUDGET.items()}
    targets["under 5 minutes"] = wall < 300
    targets["under 300 CPU seconds"] = cpu < 300
    record("demo", "python -m tasknet_edge.benchmarks.demo_run (runs tasknet demo, as make demo does)", rows,
           out_dir=figures, extra={"targets": targets, "seconds": round(wall, 1), "cpu_seconds": round(cpu, 1),
                                   "load_1min": list(loads), "accuracy": {f"{s} z{z}": a for (s, z), a in acc.items()},
                                   "printed": printed(demo, home)}, measured=measured)
    print(json.dumps({"rows": rows, "targets": targets}, indent=2))
    return 0 if all(targets.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
