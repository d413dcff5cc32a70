"""Time the emulated Edge TPU check on a ~5 MB full-integer model (target: under 2 s).

The check runs inside every ``--target edgetpu`` export and on strangers' files, so it must stay cheap next to
the conversion itself.  Two figures: ``check_model`` in-process (warm), and the ``tasknet check`` command end to
end in a fresh process (interpreter start, imports, reading, the log and JSON written) -- what a user waits for.
The model is built once with TensorFlow and cached under /tmp; later runs only time.

    python -m tasknet_edge.benchmarks.check_bench [--model X.tflite] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tasknet_edge.bench.figures import record
from tasknet_edge.store.artifacts import atomic_path

CACHE = Path(os.environ.get("TASKNET_BENCH_CACHE", "/tmp/tasknet_edge_bench")) / "check_bench_mobilenetv2_int8.tflite"


def build_model(path: Path = CACHE) -> Path:
    """A ~5 MB int8 MobileNetV2, converted once and cached."""
    if path.is_file():
        return path
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    import tensorflow as tf

    # MobileNetV2 (alpha 1.3, random weights: no download): ~5.4 M parameters in ~65 operations, the
    # shape of a real robot-side network; 96x96 input keeps the conversion quick.
    model = tf.keras.applications.MobileNetV2(
        input_tensor=tf.keras.layers.Input((96, 96, 3), batch_size=1), alpha=1.3, weights=None)

    def representative() -> object:
        rng = np.random.default_rng(0)
        for _ in range(4):
            yield [rng.standard_normal((1, 96, 96, 3)).astype(np.float32)]

    conv = tf.lite.TFLiteConverter.from_keras_model(model)
    conv.optimizations = [tf.lite.Optimize.DEFAULT]
    conv.representative_dataset = representative
    conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    conv.inference_input_type = conv.inference_output_type = tf.int8
    data = conv.convert()
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="time this .tflite instead of the cached 5 MB model")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args()
    path = args.model or build_model()

    t0 = time.perf_counter()
    from tasknet_edge.check.emulator import check_model
    from tasknet_edge.check.facts import format_size

    report = check_model(path, real_compiler=False)
    cold = time.perf_counter() - t0  # includes importing the tflite package (~200 modules) and reading
    warm = []
    for _ in range(max(args.repeat, 1)):
        t = time.perf_counter()
        check_model(path, real_compiler=False)
        warm.append(time.perf_counter() - t)
    print(f"model: {path} ({format_size(path.stat().st_size)}, {report.ops_total} ops, "
          f"verdict {report.verdict}, {format_size(report.param_bytes)} of Edge TPU parameters)")
    print(f"check_model: {statistics.median(warm) * 1000:.1f} ms median of {len(warm)} warm runs "
          f"(min {min(warm) * 1000:.1f} ms); first call incl. imports {cold * 1000:.0f} ms")
    cli = [time_cli(path) for _ in range(max(args.repeat // 2, 1))]
    print(f"tasknet check (fresh process, end to end): {statistics.median(cli) * 1000:.0f} ms median of "
          f"{len(cli)} (max {max(cli) * 1000:.0f} ms); target < 2000 ms")
    record("check_bench", "python -m tasknet_edge.benchmarks.check_bench",
           [(f"tasknet check (emulated), {format_size(path.stat().st_size)} int8 model, {report.ops_total} ops",
             f"{statistics.median(warm) * 1000:.0f} ms in-process, {statistics.median(cli) * 1000:.0f} ms end to end")],
           out_dir=args.figures)


def time_cli(path: Path) -> float:
    """Wall time of ``tasknet check PATH`` in a new interpreter (exit 0/1 expected)."""
    with tempfile.TemporaryDirectory(prefix="tasknet-check-bench-") as out:
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "tasknet_edge.cli.main", "check", str(path), "--out", out],
                              capture_output=True, text=True, check=False)
        elapsed = time.perf_counter() - t
    if proc.returncode not in (0, 1):
        raise SystemExit(f"tasknet check exited {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return elapsed


if __name__ == "__main__":
    main()
