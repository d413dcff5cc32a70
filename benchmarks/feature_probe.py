"""How much of a cut's feature map does a Z-value code need?  The linear MSE-optimal answer (PCA), and f on it.

For a recipe's stored task net f, cut at a block: principal components of the prefix's features on the
training split, then for each Z the test features projected onto the top Z components and back, passed
through the frozen suffix.  Printed per Z: the share of feature variance kept, the reconstruction MSE per
value, f's accuracy and its agreement with f on the original features.

Why: this is the floor a task-agnostic (feature-MSE) codec should reach on MSE (its trained ``recon_loss``
is the same quantity), and it says before any codec is trained whether task-aware training *can* beat
task-agnostic at that cut: where f keeps its accuracy on a few principal components, the feature map holds
little beyond the task, and a reconstruction-trained codec keeps the task too (the terrain net at 5c).

    python -m tasknet_edge.benchmarks.feature_probe [--recipe terrain] [--cut 5c] [--z 8,16,32,64,128]
        [--fit-samples 3200] [--out runs/feature-probe]

Uses the feature cache that ``tasknet train --cut`` builds (the prefix runs once).  ``TASKNET_HOME``
selects another stored task net.  Writes ``probe.json`` into ``--out`` when given.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from tasknet_edge.cli.lists import parse_int_list

from tasknet_edge.errors import UserError
from tasknet_edge.store.artifacts import manifest, write_json
from tasknet_edge.train.context import build_context
from tasknet_edge.train.hardware import channels_last
from tasknet_edge.train.options import TrainOptions


def probe(recipe: str, cut: str, zs: list[int], fit_samples: int = 3200, *, limit: int | None = None,
          test_limit: int | None = None, home=None, log=print) -> dict:
    """PCA-Z reconstructions of the cut's test features, scored by the frozen suffix (see the module doc).

    ``limit``/``test_limit`` take data slices as in ``tasknet train`` (tests); ``home`` a task-model home.
    """
    ctx = build_context(recipe, cut=cut, opts=TrainOptions(progress=False, limit=limit, test_limit=test_limit),
                        home=home, log=log)
    if ctx.recipe.task != "classification":
        raise UserError(f"the feature probe scores classification task nets; {recipe!r} is {ctx.recipe.task}")
    shape = ctx.codec_in_shape
    dim = int(np.prod(shape))
    train = np.asarray(ctx.inputs["train"][:fit_samples], dtype=np.float64).reshape(-1, dim)
    top = min(dim, len(train))  # components a fit on these samples has
    bad = [z for z in zs if not 1 <= z <= top]
    if bad:
        raise UserError(f"Z {bad[0]} out of range: the feature map at {cut} has {dim} values and the fit uses "
                        f"{len(train)} samples; valid Z: 1..{top}")
    test = np.asarray(ctx.inputs["test"], dtype=np.float64).reshape(-1, dim)
    mean = train.mean(0)
    _, s, vt = np.linalg.svd(train - mean, full_matrices=False)
    var = s**2 / (s**2).sum()
    labels = torch.as_tensor(ctx.data.test.y)
    f_pred = ctx.targets["test"].argmax(1)

    def decide(feats: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(feats.reshape(-1, *shape).astype(np.float32))
        with torch.no_grad():
            return torch.cat([ctx.suffix(channels_last(x[i : i + 500])).argmax(1) for i in range(0, len(x), 500)])

    rows = []
    for z in zs:
        rec = (test - mean) @ vt[:z].T @ vt[:z] + mean
        pred = decide(rec)
        rows.append({"z": z, "variance_kept": float(var[:z].sum()), "mse_per_value": float(((rec - test) ** 2).mean()),
                     "accuracy": int((pred == labels).sum()) / len(labels),
                     "agreement_with_f": int((pred == f_pred).sum()) / len(labels)})
    return {"recipe": ctx.recipe.name, "cut": cut, "feature_shape": list(shape), "fit_samples": len(train),
            "test_samples": len(test), "task_model_sha256": ctx.task_sha256,
            "f_test_accuracy": int((f_pred == labels).sum()) / len(labels),
            "feature_variance_per_value": float(test.var(0).mean()), "rows": rows,
            "manifest": manifest({"recipe": ctx.recipe.name, "cut": cut, "z": zs, "fit_samples": fit_samples},
                                 {"data": ctx.data.sha256, "task_model": ctx.task_sha256})}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", default="terrain")
    ap.add_argument("--cut", default="5c")
    ap.add_argument("--z", default="8,16,32,64,128")
    ap.add_argument("--fit-samples", type=int, default=3200, help="training samples the components are fit on")
    ap.add_argument("--out", default=None, help="directory for probe.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        res = probe(args.recipe, args.cut, parse_int_list(args.z, "Z"), args.fit_samples)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{res['recipe']} cut {res['cut']}, features {tuple(res['feature_shape'])}, PCA on {res['fit_samples']} "
          f"train samples; f on the original test features: {100 * res['f_test_accuracy']:.2f}%")
    print(f"{'Z':>5} {'variance kept':>14} {'MSE/value':>10} {'accuracy':>9} {'agree f':>8}")
    for r in res["rows"]:
        print(f"{r['z']:>5} {100 * r['variance_kept']:>13.1f}% {r['mse_per_value']:>10.4f} "
              f"{100 * r['accuracy']:>8.2f}% {100 * r['agreement_with_f']:>7.2f}%")
    if args.out:
        from pathlib import Path

        write_json(Path(args.out) / "probe.json", res)
        print(f"-> {Path(args.out) / 'probe.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
