"""The first hour with a network and photos of one's own, as a new user runs it: every command with its
defaults, no hand edits, each one timed.

The user's material, made here: a torchvision-style residual CNN (``examples/usernet.py``, ``build()``,
not an ``nn.Sequential``) trained by a plain PyTorch loop of the user's own (not by tasknet), and grey
32 x 32 photos of the SYNTHETIC terrain generator (8 classes) saved as PNG files in ``photos/train/<class>/``
(3,000) and ``photos/test/<class>/`` (1,000): no validation folder, the layout most data sets come in.
Then, through the ``tasknet`` command, output to log files (not a terminal):

1. ``tasknet init --model usernet.py:build --weights usernet.pt --data photos`` writes a recipe; the run
   below uses the recipe a user writes by hand instead, naming only what they know (no class count, no
   splits, ``cuts = "auto"``), and checks that the init file loads too;
2. ``tasknet pretrain mynet.toml``: f measured (its weights, not trained);
3. ``tasknet recipes show mynet.toml``: the automatic cut points;
4. ``tasknet train mynet.toml --scheme tasknet,task-agnostic --z 4`` on the input, and ``--scheme tasknet``
   at ``--cut layer1`` (the point exported next);
5. ``tasknet export`` of the layer1 point for the Edge TPU (emulated compiler check);
6. the logs hold no carriage returns (progress bars only on a terminal);
7. ``tasknet train mynet.toml --scheme tasknet --z 4 --lr 10``: must end STUCK, exit 3, one line.

    python -m tasknet_edge.benchmarks.first_hour [--work DIR] [--figures docs/figures]

Writes ``first_hour.json`` (figures, the targets and whether each was met, the load beside each timing).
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

ROOT = Path(__file__).resolve().parents[1]
N_TRAIN, N_TEST, SIZE = 3000, 1000, 32
TOML = """[recipe]
name = "mynet"
[model]
build = "usernet.py:build"
weights = "usernet.pt"
cuts = "auto"
[data]
format = "image-folder"
path = "photos"
input_shape = [1, 32, 32]
"""


def make_photos(root: Path) -> None:
    """Terrain images as 8-bit grey PNGs in class folders (train from seed 0, test from the test seeds)."""
    import numpy as np
    from PIL import Image

    from tasknet_edge.data.terrain import CLASSES, SPLIT_SEEDS, render

    for split, n in (("train", N_TRAIN), ("test", N_TEST)):
        for k in range(n):
            seed = SPLIT_SEEDS[split] + k
            img, label = render(seed, SIZE)
            d = root / split / CLASSES[label].replace(" ", "_")
            d.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.round(img * 255).astype(np.uint8)).save(d / f"{seed}.png")


def train_user_net(work: Path, epochs: int = 10, seed: int = 0) -> float:
    """The user's own training (plain PyTorch, seeded), on their train folder; returns its test accuracy."""
    import numpy as np
    import torch
    from PIL import Image

    sys.path.insert(0, str(work))
    from usernet import build

    def load(split: str):
        classes = sorted(p.name for p in (work / "photos" / split).iterdir())
        xs, ys = [], []
        for k, c in enumerate(classes):
            for p in sorted((work / "photos" / split / c).glob("*.png")):
                xs.append(np.asarray(Image.open(p), np.float32)[None] / 255.0)
                ys.append(k)
        return torch.from_numpy(np.stack(xs)), torch.tensor(ys)

    torch.manual_seed(seed)
    x, y = load("train")
    net = build()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-4)
    steps = epochs * ((len(x) + 63) // 64)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        net.train()
        perm = torch.randperm(len(x), generator=gen)
        for i in range(0, len(x), 64):
            idx = perm[i:i + 64]
            if len(idx) < 2:
                continue
            xb = x[idx]
            flip = torch.rand(len(xb), generator=gen) < 0.5  # the user's augmentation: left-right flips
            xb = torch.where(flip[:, None, None, None], xb.flip(-1), xb)
            loss = torch.nn.functional.cross_entropy(net(xb), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    net.eval()
    xt, yt = load("test")
    with torch.no_grad():
        acc = float((net(xt).argmax(1) == yt).float().mean())
    torch.save(net.state_dict(), work / "usernet.pt")
    return acc


def cut_point(work: Path) -> Path:
    """The run directory of the layer1 point (its name carries the recipe's default lambda)."""
    (run,) = (work / "runs" / "layer1").glob("tasknet_z4_lam*_cutlayer1")
    return run


def load1() -> float:
    return round(os.getloadavg()[0], 1)


def children_cpu() -> float:
    """CPU seconds (user + system) of the finished child processes so far: a timing the load cannot stretch."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def tasknet(args: list[str], work: Path, log: Path, env: dict[str, str]) -> tuple[int, float, float, str]:
    """Run one tasknet command in ``work`` (stdout and stderr to ``log``); its exit code, seconds, CPU
    seconds and output."""
    t0, c0 = time.time(), children_cpu()
    with open(log, "w") as f:
        rc = subprocess.call([str(Path(sys.executable).parent / "tasknet"), *args], cwd=work, env=env, stdout=f,
                             stderr=subprocess.STDOUT)
    return rc, time.time() - t0, children_cpu() - c0, log.read_text()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/first-hour", help="working folder (the user's files, logs, runs)")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    ap.add_argument("--skip-stuck", action="store_true", help="leave out the --lr 10 check")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    logs = work / "logs"
    logs.mkdir(exist_ok=True)
    env = {**os.environ, "TASKNET_HOME": str(work / "home")}
    steps: dict[str, dict] = {}

    def step(name: str, cmd: list[str]) -> str:
        load0 = load1()
        rc, sec, cpu, out = tasknet(cmd, work, logs / f"{name}.log", env)
        steps[name] = {"command": "tasknet " + " ".join(cmd), "exit_code": rc, "seconds": round(sec, 1),
                       "cpu_seconds": round(cpu, 1), "load_1min_before": load0, "load_1min_after": load1()}
        print(f"{name}: exit {rc}, {sec:.0f} s, {cpu:.0f} CPU s (load {load0} -> {load1()})", flush=True)
        return out

    t0 = time.time()
    if not (work / "photos").is_dir():
        make_photos(work / "photos")
    shutil.copy(ROOT / "examples" / "usernet.py", work / "usernet.py")
    if not (work / "usernet.pt").is_file():
        user_acc = train_user_net(work)
        (work / "usernet.json").write_text(json.dumps({"test_accuracy": user_acc}))
    user_acc = json.loads((work / "usernet.json").read_text())["test_accuracy"]
    prep = time.time() - t0
    print(f"user's photos and network: {prep:.0f} s, the user's own test accuracy {user_acc:.4f}", flush=True)
    (work / "mynet.toml").write_text(TOML)
    for made in ("home", "runs"):  # a first hour starts with nothing stored: f is measured, caches are made
        shutil.rmtree(work / made, ignore_errors=True)
    t1, c1 = time.time(), children_cpu()
    (work / "init.toml").unlink(missing_ok=True)
    step("init", ["init", "--model", "usernet.py:build", "--weights", "usernet.pt", "--data", "photos",
                  "--out", "init.toml"])
    step("init_show", ["recipes", "show", "init.toml", "--resolve"])
    step("pretrain", ["pretrain", "mynet.toml"])
    shown = step("show", ["recipes", "show", "mynet.toml", "--resolve"])
    described = json.loads(shown)
    step("train_input", ["train", "mynet.toml", "--scheme", "tasknet,task-agnostic", "--z", "4",
                         "--out", "runs/input"])
    step("train_cut", ["train", "mynet.toml", "--scheme", "tasknet", "--z", "4", "--cut", "layer1",
                       "--out", "runs/layer1"])
    step("export", ["export", str(cut_point(work).relative_to(work)), "--target", "edgetpu"])
    sequence, sequence_cpu = time.time() - t1, children_cpu() - c1
    timing = (sequence, sequence_cpu)
    if args.skip_stuck:
        return summarise(work, steps, described, user_acc, timing, prep, None, args)
    summarise(work, steps, described, user_acc, timing, prep, None, args)  # recorded now, completed below
    out = step("stuck", ["train", "mynet.toml", "--scheme", "tasknet", "--z", "4", "--lr", "10",
                         "--out", "runs/lr10"])
    errors = [ln for ln in out.splitlines() if ln.startswith("error")]
    return summarise(work, steps, described, user_acc, timing, prep, errors[0] if len(errors) == 1 else None, args)


def summarise(work: Path, steps: dict[str, dict], described: dict, user_acc: float, timing: tuple[float, float],
              prep: float, stuck_line: str | None, args: argparse.Namespace) -> int:
    """The figures and targets of one walk-through, recorded; exit 0 when every target is met."""
    from tasknet_edge.bench.figures import record

    logs = work / "logs"
    sequence, sequence_cpu = timing

    def points(d: str) -> dict[str, dict]:
        return {p["scheme"]: p for p in json.loads((work / d / "results.json").read_text())["points"]}

    task = json.loads(next((work / "home" / "models" / "mynet").glob("*/task_model.json")).read_text())
    f_acc = task["test_accuracy"]
    inp, cut = points("runs/input"), points("runs/layer1")
    rep = json.loads((cut_point(work) / "export_edgetpu" / "export.json").read_text())
    err = {s: 1 - p["test_accuracy"] for s, p in inp.items()}
    carriage = sum(p.read_text().count("\r") for p in logs.glob("*.log"))
    targets = {
        "f measured (not trained)": bool(task.get("adopted_from")) and task.get("train_seconds") is None,
        "tasknet Z=4 on the input within 5 pt of f": f_acc - inp["tasknet"]["test_accuracy"] <= 0.05,
        "tasknet error <= 1/1.5 of task-agnostic's (Z=4, input)": err["tasknet"] <= err["task-agnostic"] / 1.5,
        "export at layer1: every op mapped (emulated)": rep["ops_on_edgetpu"] == rep["ops_total"],
        "deployed within 1 pt of PyTorch": abs(rep["int8_test_accuracy"] - cut["tasknet"]["test_accuracy"]) <= 0.01,
        "the sequence under 10 minutes": sequence < 600,
        # what two idle cores can do in 10 minutes: a bound the load cannot stretch (CPU seconds), needed
        # (not enough: a command's serial parts use one core) for the wall-time target above
        "the sequence under 1200 CPU seconds (2 cores x 10 minutes)": sequence_cpu < 1200,
        "no point STUCK with the defaults": not any(p.get("stuck") for p in [*inp.values(), *cut.values()]),
        "logs without carriage returns": carriage == 0,
        "every command exit 0": all(s["exit_code"] == 0 for k, s in steps.items() if k != "stuck"),
    }
    if "stuck" in steps:
        targets["--lr 10 ends STUCK, exit 3, one line"] = steps["stuck"]["exit_code"] == 3 and stuck_line is not None
    figures = {
        "user_net_test_accuracy_own_loop": user_acc, "f_test_accuracy": f_acc, "f_valid_accuracy": task["valid_accuracy"],
        "auto_cuts": described["cuts"], "cut_shapes": described.get("cut_shapes"),
        "classes_from": described.get("classes_from"), "splits": task.get("data_splits"),
        "default_lam": described.get("default_lam"),
        "input_z4": {s: {"test_accuracy": p["test_accuracy"], "steps": p.get("steps"), "epochs": p.get("epochs"),
                         "train_seconds": round(p["train_seconds"], 1), "stuck": p.get("stuck")} for s, p in inp.items()},
        "layer1_z4": {s: {"test_accuracy": p["test_accuracy"], "train_seconds": round(p["train_seconds"], 1),
                          "stuck": p.get("stuck")} for s, p in cut.items()},
        "export_layer1": {"ops_on_edgetpu": rep["ops_on_edgetpu"], "ops_total": rep["ops_total"],
                          "int8_test_accuracy": rep["int8_test_accuracy"],
                          "float_test_accuracy": rep["float_test_accuracy"]},
        "error_ratio_task_agnostic_over_tasknet": err["task-agnostic"] / max(err["tasknet"], 1e-9),
        "sequence_seconds": round(sequence, 1), "sequence_cpu_seconds": round(sequence_cpu, 1),
        "preparation_seconds": round(prep, 1),
        "stuck_line": stuck_line, "carriage_returns_in_logs": carriage,
    }
    rows = [
        ("f (user's ResNet, own weights, measured)", f"{100 * f_acc:.2f}% test"),
        (f"tasknet Z=4, input (lambda {described.get('default_lam'):g})", f"{100 * inp['tasknet']['test_accuracy']:.2f}%"),
        ("task-agnostic Z=4, input", f"{100 * inp['task-agnostic']['test_accuracy']:.2f}% "
                                     f"(error {figures['error_ratio_task_agnostic_over_tasknet']:.2f}x tasknet's)"),
        ("tasknet Z=4, cut layer1", f"{100 * cut['tasknet']['test_accuracy']:.2f}%"),
        ("export at layer1 (emulated check)", f"{rep['ops_on_edgetpu']}/{rep['ops_total']} ops mapped, deployed "
                                              f"{100 * rep['int8_test_accuracy']:.2f}%"),
        ("the sequence, defaults, shared machine", f"{sequence:.0f} s, {sequence_cpu:.0f} CPU s (load "
                                                   f"{steps['init']['load_1min_before']}-"
                                                   f"{steps['export']['load_1min_after']})"),
    ]
    record("first_hour", "python -m tasknet_edge.benchmarks.first_hour", rows, out_dir=args.figures,
           extra={"figures": figures, "targets": targets, "steps": steps})
    print(json.dumps({"figures": figures, "targets": targets}, indent=2))
    return 0 if all(targets.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
