"""Probe models for the emulated check's RESIZE rule: one small full-int8 model per hypothesis (scale, size,
align_corners, half_pixel_centers, bilinear or nearest), converted by TensorFlow as a user's model would be.

Each probe is ``1x1 CONV_2D -> RESIZE -> 1x1 CONV_2D``, so the resize sits inside what would be the Edge TPU
subgraph.  The emulation judges every probe; when a real ``edgetpu_compiler`` is on PATH it compiles each one
too and the record says, probe by probe, whether the two place the resize alike -- which is how the rule's
assumptions ('resize-grid', 'resize-size', 'resize-version' in ``tasknet_edge.check.facts.ASSUMPTIONS``) can be
confirmed or corrected on a machine that has the compiler.  Without one, the record holds the emulation's
predictions only and says so.

    python -m tasknet_edge.benchmarks.check_resize_probe [--out runs/bench/resize_probe] [--figures DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

# (name, input HxW, output HxW, channels, align_corners, half_pixel_centers, method)
PROBES: tuple[tuple[str, tuple[int, int], tuple[int, int], int, bool, bool, str], ...] = (
    ("bilinear-x2", (16, 16), (32, 32), 8, False, False, "bilinear"),
    ("bilinear-x2-align", (17, 17), (33, 33), 8, True, False, "bilinear"),
    ("bilinear-x2-align-off-grid", (16, 16), (32, 32), 8, True, False, "bilinear"),
    ("bilinear-x1.5", (20, 20), (30, 30), 8, False, False, "bilinear"),
    ("bilinear-x33-from-1x1", (1, 1), (33, 33), 64, False, False, "bilinear"),
    ("bilinear-x33-from-1x1-align", (1, 1), (33, 33), 64, True, False, "bilinear"),
    ("bilinear-x16-align-2mib", (33, 33), (513, 513), 8, True, False, "bilinear"),
    ("bilinear-x16-align-5mib", (33, 33), (513, 513), 21, True, False, "bilinear"),
    ("bilinear-x2-4mib", (64, 64), (128, 128), 256, False, False, "bilinear"),
    ("bilinear-x2-8mib", (256, 256), (512, 512), 32, False, False, "bilinear"),
    ("bilinear-down-x2", (32, 32), (16, 16), 8, False, False, "bilinear"),
    ("bilinear-half-pixel", (16, 16), (32, 32), 8, False, True, "bilinear"),
    ("nearest-x2", (20, 20), (40, 40), 32, False, False, "nearest"),
    ("nearest-x2-half-pixel", (20, 20), (40, 40), 32, False, True, "nearest"),
)


def _convert(hw_in: tuple[int, int], hw_out: tuple[int, int], channels: int, align: bool, half_pixel: bool,
             method: str) -> bytes:
    import numpy as np
    import tensorflow as tf

    resize = (tf.compat.v1.image.resize_bilinear if method == "bilinear"
              else tf.compat.v1.image.resize_nearest_neighbor)
    layers = tf.keras.layers
    x_in = layers.Input((*hw_in, channels), batch_size=1)
    x = layers.Conv2D(channels, 1)(x_in)
    x = layers.Lambda(lambda t: resize(t, hw_out, align_corners=align, half_pixel_centers=half_pixel))(x)
    model = tf.keras.Model(x_in, layers.Conv2D(channels, 1)(x))
    conv = tf.lite.TFLiteConverter.from_keras_model(model)
    conv.optimizations = [tf.lite.Optimize.DEFAULT]
    rng = np.random.default_rng(0)
    conv.representative_dataset = lambda: ([rng.standard_normal((1, *hw_in, channels)).astype(np.float32)]
                                           for _ in range(2))
    conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    conv.inference_input_type = conv.inference_output_type = tf.int8
    return conv.convert()


def _real_placement(exe: str, model: Path, out_dir: Path, resize_output: str) -> bool | None:
    """Whether the real compiler mapped the resize (its output tensor is gone into the Edge TPU subgraph or
    written by an edgetpu-custom-op); None when it did not compile the probe."""
    from tasknet_edge.check.reader import compiled_placement

    proc = subprocess.run([exe, "-s", "-o", str(out_dir), str(model)], capture_output=True, text=True,
                          timeout=300, check=False)
    compiled = out_dir / f"{model.stem}_edgetpu.tflite"
    if proc.returncode != 0 or not compiled.is_file():
        return None
    return compiled_placement(compiled).get(resize_output, True)


def probe(row: tuple[Any, ...], out: Path, exe: str | None) -> dict[str, Any]:
    from tasknet_edge.check.emulator import check_model

    name, hw_in, hw_out, channels, align, half_pixel, method = row
    path = out / f"resize_{name}.tflite"
    path.write_bytes(_convert(hw_in, hw_out, channels, align, half_pixel, method))
    report = check_model(path, real_compiler=False)
    (resize,) = [r for r in report.ops if r.op.startswith("RESIZE_")]
    real = _real_placement(exe, path, out, resize.output) if exe else None
    return {"probe": name, "op": resize.op, "version": resize.version, "input_hw": list(hw_in),
            "output_hw": list(hw_out), "channels": channels, "align_corners": align, "half_pixel_centers": half_pixel,
            "emulated_on_edgetpu": resize.on_edgetpu, "emulated_status": resize.status, "reason": resize.reason,
            "real_on_edgetpu": real, "agrees": None if real is None else real == resize.on_edgetpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench/resize_probe"), help="where the probes go")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args()
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    args.out.mkdir(parents=True, exist_ok=True)
    exe = shutil.which("edgetpu_compiler")
    t0 = time.perf_counter()
    rows = [probe(row, args.out, exe) for row in PROBES]
    for r in rows:
        real = "real: -" if r["real_on_edgetpu"] is None else f"real: {'TPU' if r['real_on_edgetpu'] else 'CPU'}"
        print(f"{r['probe']:<30} v{r['version']} emulated: {'TPU' if r['emulated_on_edgetpu'] else 'CPU'}  {real}")
    mapped = sum(r["emulated_on_edgetpu"] for r in rows)
    compared = [r for r in rows if r["agrees"] is not None]
    verdict = (f"{sum(r['agrees'] for r in compared)} of {len(compared)} agree with the real edgetpu_compiler"
               if compared else "no real edgetpu_compiler on PATH: the emulation's predictions only")
    summary = {"probes": rows, "real_compiler": exe, "elapsed_s": round(time.perf_counter() - t0, 1)}
    (args.out / "resize_probe.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{mapped} of {len(rows)} probe resizes map in the emulation; {verdict}; wrote {args.out}")
    from tasknet_edge.bench.figures import record

    record("check_resize_probe", "python -m tasknet_edge.benchmarks.check_resize_probe",
           [("emulated Edge TPU check: RESIZE probes (TF-converted, scale/size/flags varied)",
             f"{mapped} of {len(rows)} map in the emulation; {verdict}")],
           out_dir=args.figures, extra={"probes": rows})


if __name__ == "__main__":
    main()
