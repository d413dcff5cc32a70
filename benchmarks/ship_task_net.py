"""Make the MNIST task net the package ships (``tasknet_edge/recipes/mnist_task_net.pt`` and its record
``mnist_task_net.json``): ``tasknet pretrain mnist`` (seed 0, one thread) in a fresh TASKNET_HOME, then
its weights and record copied beside the recipe.  ``tasknet demo`` adopts them (checks the record's
hashes, measures them on the data) instead of pre-training for ~4-5 minutes.

    python -m tasknet_edge.benchmarks.ship_task_net --home /tmp/ship-home

Reuses a task net already stored in ``--home``.  Writes each file under a temporary name, then renames.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

from tasknet_edge.recipes import get_recipe

COMMAND = "tasknet pretrain mnist --seed 0 --threads 1"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--home", required=True, help="a TASKNET_HOME to pre-train in (fresh, or holding the run)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from tasknet_edge.models.store import model_dir, pretrain
    recipe = get_recipe("mnist")
    home = Path(args.home)
    info = pretrain(recipe, home=home, seed=0, progress=False)
    src = model_dir(recipe, info["data_sha256"], home) / info["weights"]
    dst = recipe.shipped_weights
    record = {"command": COMMAND, "seed": 0,
              **{k: info.get(k) for k in ("file_sha256", "state_sha256", "data_sha256", "data_source",
                                          "valid_accuracy", "test_accuracy", "train_seconds", "history")},
              "made": info["manifest"]["created"], "manifest": info["manifest"]}
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    rec_path = dst.with_suffix(".json")
    tmp = rec_path.with_name(rec_path.name + ".tmp")
    tmp.write_text(json.dumps(record, allow_nan=False, indent=2) + "\n")
    os.replace(tmp, rec_path)
    print(f"{dst} ({dst.stat().st_size} B, valid {record['valid_accuracy']:.4f}, test {record['test_accuracy']:.4f})"
          f" and {rec_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
