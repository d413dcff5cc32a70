"""The mpnet2d recipe: the paper's motion-planning experiment (Section "Robotic Motion Planning").

A drone senses an obstacle cloud and sends a compressed code of MPNet's 28-value obstacle embedding;
the server decodes it and plans with MPNet's planning network.  The task network f is MPNet (trained
here by ``tasknet pretrain mpnet2d`` on generated environments, :mod:`tasknet_edge.planning`); the cut
is the embedding; the planner's **side inputs** (current and goal configuration) are the server's own
and never reach the robot's model or the codec.  The task is a regression (f's next waypoint), and a
point is scored by planning: success rate and path cost relative to the exact expert on the seen,
unseen and out-of-domain (SYNTHETIC Mars-like) test splits.

Points train natively (:meth:`MPNetRecipe.train_point`): the codec trains on cached embeddings around
the frozen planner, so no generic training context is built.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tasknet_edge.errors import UserError, choices
from tasknet_edge.recipes.base import Recipe

SCHEMES = ("tasknet", "task-aware", "task-agnostic", "uncompressed")
CUT = "embedding"
TEST_SPLITS = ("seen", "unseen", "ood")


class MPNetRecipe(Recipe):
    """MPNet on simple-2D (7 boxes), compressed at its 28-value obstacle embedding."""

    name = "mpnet2d"
    summary = ("MPNet motion planning on generated simple-2D boxes (seen/unseen test) and SYNTHETIC Mars-like "
               "steep-slope clouds (out of domain); exact visibility-graph expert; metric: planning success")
    task = "regression"
    input_shape = (2800,)
    side_inputs = ("current", "goal")  # the planner's, on the server: they bypass the codec
    schemes = SCHEMES
    default_zs = [1, 2, 4, 8, 28]
    default_lam = 0.01
    # Sizes chosen so that generation and pre-training fit ~20 minutes of one core (README: measured): MPNet's
    # encoder, its planner's layers at half width (at full width one epoch took 4x as long) predicting moves of
    # at most 4 units, trained on the expert's paths cut into such steps, the turns weighted up; the learning
    # rate annealed over all epochs and the best validation epoch kept
    net_kwargs: dict[str, Any] = {"encoder_width": 1.0, "planner_width": 0.5, "dropout": 0.2, "move_scale": 4.0}
    pretrain_kwargs: dict[str, Any] = {"cae_epochs": 8, "epochs": 4, "lr": 1e-3, "batch_size": 128,
                                       "spacing": 4.0, "turn_weight": 8.0}
    # reconstruction alone runs no planner: it gets more epochs for the same time
    train_defaults: dict[str, Any] = {"epochs": 3, "baseline_epochs": 10, "message": "scalar"}
    codec_kwargs: dict[str, Any] = {"hidden": 64}
    native_options = ("epochs",)  # the TrainOptions a native point takes (the rest do not apply)
    # How every planner is scored, chosen on the validation split (benchmarks/mpnet_loop.py): the planner
    # samples with MPNet's dropout rate 0.5 (it trains at 0.2), the replans explore with Gaussian noise of
    # 2 units, a successful path is shortcut over points 1 unit apart and string-pulled, and each problem
    # is planned 4 times, the shortest successful path kept
    plan_dropout = 0.5
    loop_kwargs: dict[str, Any] = {"max_steps": 80, "replans": 10, "explore": 2.0, "shortcut": 1.0, "pull": 10,
                                   "samples": 4}

    def __init__(self, planning=None):
        from tasknet_edge.planning.dataset import PlanningConfig

        self.planning = planning or PlanningConfig()

    @property
    def loop(self):
        """The planning loop's settings (:class:`tasknet_edge.planning.planner.Loop`)."""
        from tasknet_edge.planning.planner import Loop

        return Loop(**self.loop_kwargs)

    def plan_step(self, planner):
        """The planner as the loop's step function, sampling its dropout at :attr:`plan_dropout`."""
        from tasknet_edge.planning import train as T

        return T.planner_step(planner, self.plan_dropout)

    @property
    def spacing(self) -> float | None:
        """The longest expert step f trains on (and codecs are trained over); None: the expert's edges."""
        return self.pretrain_kwargs.get("spacing")

    def cuts(self, model=None) -> list[str]:
        return [CUT]

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "schemes": list(SCHEMES),
                "planning": asdict(self.planning), "net": dict(self.net_kwargs)}

    def load_data(self, data_dir: str | Path | None = None):
        raise UserError("mpnet2d generates planning problems, not input arrays: use 'tasknet pretrain mpnet2d' "
                        "and 'tasknet train mpnet2d' (see tasknet_edge.planning)")

    def build_task_model(self, image_size: int | None = None):
        from tasknet_edge.planning.nets import MPNet

        return MPNet(**self.net_kwargs)

    # ------------------------------------------------------------------------------------ data, f

    def planning_data(self, home: Path | None = None, log=print):
        from tasknet_edge.models.store import tasknet_home
        from tasknet_edge.planning.dataset import load

        return load(self.planning, (home or tasknet_home()) / "cache" / self.name, log=log)

    def _model_dir(self, home: Path | None) -> Path:
        """One stored MPNet per data and architecture (as every task model here); ``--force`` remakes it."""
        from tasknet_edge.models.store import tasknet_home

        ident = {"recipe": self.name, "data_sha256": self.planning.sha256(), "net": self.net_kwargs,
                 "pretrain": self.pretrain_kwargs}
        key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]
        return (home or tasknet_home()) / "models" / self.name / key

    def pretrain_task_net(self, *, home: Path | None = None, epochs: int | None = None, seed: int = 0,
                          force: bool = False, log=print) -> dict[str, Any]:
        """``tasknet pretrain mpnet2d``: generate the data (cached), train MPNet, score it by planning on
        every split, and store it with its record.  A stored one is reused unless ``force``."""
        import torch

        from tasknet_edge.planning import train as T
        from tasknet_edge.planning.planner import ratio_text
        from tasknet_edge.store.artifacts import manifest, save_checkpoint, state_dict_sha256, write_json

        kwargs = {**self.pretrain_kwargs, **({"epochs": epochs} if epochs is not None else {})}
        out = self._model_dir(home)
        info_path = out / "task_model.json"
        if info_path.exists() and not force:
            from tasknet_edge.store.artifacts import read_json

            info = read_json(info_path, "task model record")
            log(f"task model for {self.name} already stored: valid success {info['valid']['success_rate']:.4f} ({out})")
            return info
        t0, c0 = time.time(), time.process_time()
        splits, cae = self.planning_data(home, log=log)
        gen_cpu = time.process_time() - c0
        net, record = T.pretrain(splits, cae, **self.net_kwargs, seed=seed, log=log, loop=self.loop,
                                 plan_dropout=self.plan_dropout, **kwargs)
        step = self.plan_step(net.planner)
        scores = {s: T.evaluate(step, T.embed(net.encoder, splits[s].clouds).numpy(), splits[s], seed=seed,
                                loop=self.loop) for s in ("valid", *TEST_SPLITS)}
        out.mkdir(parents=True, exist_ok=True)
        file_sha = save_checkpoint(out / "task_model.pt", {"state_dict": net.state_dict()})
        info = {"recipe": self.name, "weights": "task_model.pt", "file_sha256": file_sha,
                "state_sha256": state_dict_sha256(net), "data_sha256": self.planning.sha256(),
                "data_source": "generated: tasknet_edge.planning (simple-2D boxes; SYNTHETIC Mars-like ood)",
                "planning": asdict(self.planning), "net": self.net_kwargs, "pretrain": kwargs, "seed": seed,
                **scores, "test_accuracy": None, "valid_accuracy": None, "task_metric": "planning_success",
                "generation_cpu_seconds": gen_cpu, "cpu_seconds": time.process_time() - c0,
                "wall_seconds": time.time() - t0, "torch_threads": torch.get_num_threads(), **record,
                "manifest": manifest({"recipe": self.name, "seed": seed, **kwargs}, {"data": self.planning.sha256()})}
        write_json(info_path, info)
        log(f"task model for {self.name}: " + ", ".join(f"{s} success {v['success_rate']:.4f} (cost/expert "
                                                     f"{ratio_text(v['cost_ratio'])})" for s, v in scores.items())
            + f"; {info['cpu_seconds']:.0f} s of CPU -> {out / 'task_model.pt'}")
        return info

    def load_task_net(self, home: Path | None = None):
        """The stored MPNet (frozen) and its record; a clear error when ``tasknet pretrain`` has not run."""
        from tasknet_edge.store.artifacts import load_checkpoint, read_json

        out = self._model_dir(home)
        if not (out / "task_model.json").exists():
            raise UserError(f"no task model for {self.name} in {out.parent}; run 'tasknet pretrain {self.ref}' first")
        info = read_json(out / "task_model.json", "task model record")
        ckpt = load_checkpoint(out / "task_model.pt", "mpnet2d task model", sha256=info.get("file_sha256"),
                               fix="run 'tasknet pretrain mpnet2d --force'")
        net = self.build_task_model()
        net.load_state_dict(ckpt["state_dict"])
        net.eval()
        net.requires_grad_(False)
        return net, info

    # ------------------------------------------------------------------------------------ points

    def check_point(self, scheme: str, z: int | None, lam: float | None, cut: str | None = None,
                    seed: int = 0, **opts: Any) -> None:
        from tasknet_edge.planning.nets import EMBEDDING

        if scheme not in SCHEMES:
            raise choices("scheme", scheme, SCHEMES)
        if cut not in (None, CUT):
            raise UserError(f"mpnet2d has one cut, {CUT!r} (the obstacle embedding); got {cut!r}")
        if scheme != "uncompressed" and (z is None or not 1 <= z <= EMBEDDING):
            raise UserError(f"Z must be 1 to {EMBEDDING} (the embedding's size) for mpnet2d, got {z!r}")

    def train_point(self, scheme: str, z: int | None, lam: float | None, cut: str | None = None,
                    run_dir: Path | None = None, seed: int = 0, epochs: int = 10, home: Path | None = None,
                    log=print, **_opts: Any) -> dict[str, Any]:
        """Train one codec at the embedding cut (f frozen), save it in ``run_dir/codec.pt``, and score it
        by planning on the valid and test splits; returns the point's metrics."""
        import torch

        from tasknet_edge.planning import train as T
        from tasknet_edge.planning.nets import EMBEDDING, EmbeddingCodec
        from tasknet_edge.store.artifacts import save_checkpoint

        self.check_point(scheme, z, lam, cut, seed=seed)
        net, info = self.load_task_net(home)
        splits, _ = self.planning_data(home, log=log)
        t0 = time.process_time()
        extra: dict[str, Any] = {}
        codec = None
        if scheme != "uncompressed":
            torch.manual_seed(seed)
            codec = EmbeddingCodec(int(z), **self.codec_kwargs)
            lam = 0.0 if scheme == "task-aware" else lam
            hist = T.train_codec(net, codec, splits, objective="recon" if scheme == "task-agnostic" else "task",
                                 lam=float(lam or 0.0), epochs=epochs, seed=seed, spacing=self.spacing, log=log)
            extra["history"] = hist["history"]
            if run_dir is not None:
                run_dir.mkdir(parents=True, exist_ok=True)
                extra["codec_sha256"] = save_checkpoint(run_dir / "codec.pt", {
                    "state_dict": codec.state_dict(), "config": {"z": int(z), **self.codec_kwargs},
                    "task_model_sha256": info["state_sha256"]})
        train_cpu = time.process_time() - t0
        res = self.score(net, codec, splits, seed)
        losses = T.cut_losses(net, codec, splits["unseen"], self.spacing)
        return {"recipe": self.name, "scheme": scheme, "z": z, "lam": lam if scheme == "tasknet" else None,
                "cut": CUT, "seed": int(seed), "epochs": epochs if codec is not None else 0,
                "test_accuracy": None, "uncompressed_test_accuracy": None, "task_metric": "planning_success",
                **res, **losses, "message": "scalar" if codec is not None else "float32 embedding",
                "payload_bytes": int(z) if codec is not None else 4 * EMBEDDING,
                "payload_bytes_float32": 4 * (int(z) if codec is not None else EMBEDDING),
                "side_inputs": list(self.side_inputs), "task_model": info["state_sha256"],
                "train_cpu_seconds": train_cpu, "eval_cpu_seconds": time.process_time() - t0 - train_cpu, **extra}

    def score(self, net, codec, splits, seed: int = 0) -> dict[str, Any]:
        """A point's planning figures on the valid and test splits in this recipe's loop (``codec`` None:
        MPNet's own float embedding)."""
        import torch

        from tasknet_edge.planning import train as T

        step = self.plan_step(net.planner)
        res: dict[str, Any] = {"loop": self.loop_kwargs, "plan_dropout": self.plan_dropout}
        for s in ("valid", *TEST_SPLITS):
            with torch.no_grad():
                e = T.embed(net.encoder, splits[s].clouds)
                zs = e if codec is None else codec(e)
            m = T.evaluate(step, zs.numpy(), splits[s], seed=seed, loop=self.loop)
            res.update({f"success_{s}": m["success_rate"], f"first_plan_success_{s}": m["first_plan_success"],
                        f"cost_ratio_{s}": m["cost_ratio"], f"problems_{s}": m["problems"],
                        f"mean_replans_{s}": m["mean_replans"], f"mean_checks_{s}": m["mean_checks"]})
        return res

    def scored_in_loop(self, metrics: dict[str, Any]) -> bool:
        """Whether a point's metrics were planned in this recipe's loop (and dropout rate)."""
        return metrics.get("loop") == self.loop_kwargs and metrics.get("plan_dropout") == self.plan_dropout

    def rescore_point(self, run_dir: Path, home: Path | None = None, log=print) -> dict[str, Any]:
        """Plan a finished point again in this recipe's loop (its codec as trained: planning only) and
        rewrite its metrics.json, the figures it replaces kept under ``rescored``."""
        from tasknet_edge.planning.export import load_codec
        from tasknet_edge.store.artifacts import read_json, write_json

        m = read_json(run_dir / "metrics.json", "run metrics")
        if m.get("task_metric") != "planning_success":
            raise UserError(f"{run_dir} is not a point of a planning recipe")
        net, info = self.load_task_net(home)
        codec = None if m.get("z") is None else load_codec(run_dir, info["state_sha256"])
        splits, _ = self.planning_data(home, log=log)
        t0 = time.process_time()
        res = self.score(net, codec, splits, int(m.get("seed", 0)))
        old = {k: m[k] for k in res if k in m}
        m = {**m, **res, "eval_cpu_seconds": time.process_time() - t0,
             "rescored": [*m.get("rescored", []), old]}
        write_json(run_dir / "metrics.json", m)
        log(f"{run_dir.name}: re-planned in {time.process_time() - t0:.0f} s of CPU: success "
            + " / ".join(f"{100 * res[f'success_{s}']:.1f}%" for s in TEST_SPLITS) + " (seen / unseen / ood)")
        return m


RECIPE = MPNetRecipe()
