"""The training core: int8 message, losses, schemes' trainable sets, sweeps, resumability."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tasknet_edge.codec.codec import (
    CODES,
    MESSAGE_SCALE,
    Codec,
    RobotSide,
    ServerSide,
    from_message,
    quantize_message,
    to_message,
)
from tasknet_edge.codec.message import resolve_kind
from tasknet_edge.codec.schemes import SCHEMES, get_scheme, objective, recon_loss_sum, task_loss
from tasknet_edge.store.artifacts import state_dict_sha256
from tasknet_edge.train.context import build_context
from tasknet_edge.train.options import TrainOptions
from tasknet_edge.train.point import train_point
from tasknet_edge.train.sweep import sweep

REQUIRED = ["recipe", "scheme", "z", "lam", "cut", "test_accuracy", "uncompressed_test_accuracy", "task_loss",
            "recon_loss", "payload_bytes", "payload_bytes_float32", "train_seconds"]


def test_int8_message_round_trip_is_exact_on_the_grid():
    z = torch.linspace(-1, 1, 1001)
    q = to_message(z)
    assert q.dtype == torch.int8
    assert int(q.min()) == -128 and int(q.max()) == 127
    # What the decoder sees in training equals what it gets from the bytes.
    assert torch.allclose(from_message(q), quantize_message(z), atol=0)
    assert float((from_message(q) - z).abs().max()) <= 0.5 / MESSAGE_SCALE + 1 / MESSAGE_SCALE


def test_quantizer_has_a_straight_through_gradient():
    z = torch.tensor([0.1, -0.3, 0.77], requires_grad=True)
    quantize_message(z).sum().backward()
    assert torch.equal(z.grad, torch.ones(3))


def test_codec_shapes_and_message_bytes():
    c = Codec((1, 28, 28), 3, out_activation="sigmoid").eval()
    x = torch.rand(5, 1, 28, 28)
    with torch.no_grad():
        x_hat, z, kl = c(x)
    assert x_hat.shape == x.shape and z.shape == (5, 3) and float(kl) == 0.0
    assert torch.equal(to_message(c.encoder(x)), to_message(z))
    assert float(x_hat.min()) >= 0 and float(x_hat.max()) <= 1


def test_categorical_message_is_the_code_index_and_the_decoder_sees_its_one_hot():
    torch.manual_seed(0)
    c = Codec((1, 28, 28), 2, out_activation="sigmoid", message="categorical")
    x = torch.rand(6, 1, 28, 28)
    c.train()
    x_hat, onehot, _ = c(x)  # training: hard one-hot forward, softmax gradient backward
    assert onehot.shape == (6, 2 * CODES) and torch.allclose(onehot.detach().sum(1), torch.full((6,), 2.0))
    x_hat.sum().backward()
    assert c.encoder.mean.weight.grad is not None and float(c.encoder.mean.weight.grad.abs().sum()) > 0
    c.eval()
    with torch.no_grad():
        x_hat, onehot, _ = c(x)
        robot, server = RobotSide(c.encoder).eval(), ServerSide(c.decoder, torch.nn.Identity()).eval()
        q = to_message(robot(x), "categorical")
        assert q.dtype == torch.int8 and q.shape == (6, 2)  # one byte per code index
        assert torch.equal(from_message(q, "categorical"), onehot)  # the bytes carry exactly the codes used
        assert torch.allclose(server(q), x_hat, atol=1e-6)
    # every byte value names a code: -128 -> code 0, 127 -> code 255
    edge = from_message(torch.tensor([[-128, 127]], dtype=torch.int8), "categorical")
    assert edge[0, 0] == 1 and edge[0, 2 * CODES - 1] == 1 and float(edge.sum()) == 2
    with pytest.raises(ValueError, match="scalar"):
        Codec((1, 28, 28), 2, variational=True, message="categorical")
    with pytest.raises(ValueError, match="valid: scalar, categorical"):
        Codec((1, 28, 28), 2, message="vector")


def test_message_kind_auto_rule():
    assert resolve_kind("auto", 1) == "categorical"
    assert resolve_kind("auto", 3) == "categorical"
    assert resolve_kind("auto", 4) == "scalar"
    assert resolve_kind("categorical", 32) == "categorical"
    assert resolve_kind("auto", 1, variational=True) == "scalar"  # the VAE's code is continuous
    assert resolve_kind("categorical", 1, variational=True) == "scalar"
    with pytest.raises(ValueError, match="valid: scalar, categorical"):
        resolve_kind("ternary", 3)


def test_point_config_records_the_built_message_kind():
    """A sweep's resume key names the kind a point was built with, so a changed "auto" rule cannot reuse a
    point of the old kind; points recorded with "auto" still resume when their metrics name the same kind."""
    from tasknet_edge.train.points import CONFIG_VERSION, point_config, same_config

    o = TrainOptions()
    assert point_config("mnist", "tasknet", 3, 0.01, None, o)["message"] == "categorical"
    assert point_config("mnist", "tasknet", 8, 0.01, None, o)["message"] == "scalar"
    assert point_config("mnist", "task-agnostic", 1, 0.0, None, o)["message"] == "scalar"
    assert point_config("mnist", "uncompressed", None, 0.0, None, o)["message"] == "auto"
    cfg = point_config("mnist", "tasknet", 3, 0.01, None, o)
    assert cfg["config_version"] == CONFIG_VERSION and cfg["augment"] == "none" and cfg["rate_weight"] == 0.0
    # version 1 left out the options at their old defaults and could say "auto": migrated, not dropped
    legacy = {k: v for k, v in cfg.items() if k not in ("config_version", "augment", "rate_weight")}
    legacy["message"] = "auto"
    assert same_config(legacy, cfg, {"message": "categorical"})
    assert not same_config(legacy, cfg, {"message": "scalar"})  # trained under the old rule: retrain
    assert not same_config({**legacy, "augment": "flips"}, cfg, {"message": "categorical"})
    # "auto" precision was bf16 only where the CPU had it: the metrics say what trained
    assert same_config({**legacy, "precision": "auto"}, cfg, {"message": "categorical", "training_precision": "fp32"})
    assert not same_config({**legacy, "precision": "auto"}, cfg, {"message": "categorical",
                                                                   "training_precision": "bf16"})
    assert not same_config({**cfg, "epochs": 9}, cfg, {"message": "categorical"})
    assert not same_config({**cfg, "message": "auto"}, cfg, {"message": "categorical"})  # v2 names its kind


def test_rise_steps_set_the_one_cycle_peak_and_only_a_given_rise_enters_the_config():
    """--rise-steps moves the peak learning rate to that step (at most 90% in); left at its default (15%),
    the resume key is the one recorded before the option existed.  The demo keeps the full-budget rise."""
    from tasknet_edge.cli.cmd_train import DEMO_EPOCHS, DEMO_RISE_STEPS, demo_options

    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.budget import rise_fraction
    from tasknet_edge.train.points import point_config

    for rise, total in ((None, 782), (469, 782), (5000, 782)):
        opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1.0, total_steps=total,
                                                    pct_start=rise_fraction(rise, total))
        lrs = []
        for _ in range(total):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        peak = int(np.argmax(lrs))
        assert abs(peak - {None: 0.15 * total, 469: 469, 5000: 0.9 * total}[rise]) <= 2, (rise, peak)
    cfg = point_config("mnist", "tasknet", 1, 0.01, None, TrainOptions())
    assert "rise_steps" not in cfg
    assert point_config("mnist", "tasknet", 1, 0.01, None, TrainOptions(rise_steps=469))["rise_steps"] == 469
    demo = demo_options(get_recipe("mnist"))
    assert demo.epochs == DEMO_EPOCHS and demo.rise_steps == DEMO_RISE_STEPS == round(0.15 * 8 * 391)
    with pytest.raises(Exception, match="rise steps"):
        TrainOptions(rise_steps=0).validate()


def test_task_loss_is_zero_only_when_outputs_agree():
    y = torch.randn(8, 10)
    assert float(task_loss("classification", y, y)) == pytest.approx(0.0, abs=1e-6)
    assert float(task_loss("classification", y, torch.randn(8, 10))) > 0.01
    assert float(task_loss("regression", y, y + 1)) == pytest.approx(1.0)
    labels = torch.randint(0, 10, (8,))
    assert float(task_loss("classification", y, y, labels)) == pytest.approx(
        float(torch.nn.functional.cross_entropy(y, labels)))


def test_soft_target_temperature():
    y = torch.randn(8, 10) * 5
    assert float(task_loss("classification", y, y, temperature=4.0)) == pytest.approx(0.0, abs=1e-5)
    y_hat = torch.randn(8, 10)
    soft = torch.nn.functional.kl_div(torch.log_softmax(y_hat / 4, 1), torch.log_softmax(y / 4, 1),
                                      log_target=True, reduction="batchmean") * 16
    assert float(task_loss("classification", y, y_hat, temperature=4.0)) == pytest.approx(float(soft), rel=1e-5)
    assert float(task_loss("regression", y, y_hat, temperature=4.0)) == pytest.approx(
        float(task_loss("regression", y, y_hat)))


def test_recipe_training_defaults_and_overrides():
    from tasknet_edge.errors import UserError
    from tasknet_edge.train.points import train_options

    o = train_options("mnist")
    assert (o.epochs, o.temperature, o.warmup_steps) == (5, 4.0, 0)
    o = train_options("mnist", epochs=2, temperature=None)
    assert (o.epochs, o.temperature) == (2, 4.0)
    assert train_options("terrain").epochs == 5
    assert train_options("linear").temperature == 1.0
    with pytest.raises(UserError, match="temperature"):
        train_options("mnist", temperature=0.0)
    with pytest.raises(UserError, match="precision"):
        train_options("mnist", precision="fp8")
    assert train_options("mnist", precision="fp32").precision == "fp32"


def test_task_agnostic_baseline_epochs():
    """The reconstruction-only fit gets the recipe's baseline epochs; --epochs alone sets every scheme's."""
    from tasknet_edge.errors import UserError
    from tasknet_edge.train.options import scheme_options
    from tasknet_edge.train.points import point_config as _point_config
    from tasknet_edge.train.points import train_options

    o = train_options("terrain")
    assert (scheme_options(o, "task-agnostic").epochs, scheme_options(o, "task-aware").epochs) == (20, 5)
    assert scheme_options(o, "tasknet").baseline_epochs is None
    quick = train_options("terrain", epochs=3)
    assert scheme_options(quick, "task-agnostic").epochs == 3 and quick.baseline_epochs is None
    both = train_options("terrain", epochs=3, baseline_epochs=5)
    assert scheme_options(both, "task-agnostic").epochs == 5 and scheme_options(both, "tasknet").epochs == 3
    assert scheme_options(train_options("mnist"), "task-agnostic").epochs == 5  # none set: epochs
    # a point's config records the epochs it trains with, and nothing else changes for the other schemes
    cfg = _point_config("terrain", "task-agnostic", 16, 0.0, "5c", o)
    assert cfg["epochs"] == 20 and "baseline_epochs" not in cfg
    assert _point_config("terrain", "tasknet", 16, 1e-4, "5c", o)["epochs"] == 5
    # the VAE's KL annealing is part of its config (runs trained without it are not resumed as equal)
    assert cfg["kl_warmup_epochs"] == 1.0 and "kl_warmup_epochs" not in _point_config("mnist", "tasknet", 3, 0.01,
                                                                                      None, o)
    with pytest.raises(UserError, match="baseline epochs"):
        train_options("terrain", baseline_epochs=0)


def test_categorical_epochs():
    """Points with categorical bytes get the recipe's categorical epochs (MNIST: Z <= 3 under "auto"), the
    VAE and scalar points its epochs; --epochs alone sets every point's; the config records what trains."""
    from tasknet_edge.errors import UserError
    from tasknet_edge.train.options import scheme_options
    from tasknet_edge.train.points import point_config as _point_config
    from tasknet_edge.train.points import train_options

    o = train_options("mnist")
    assert [scheme_options(o, "tasknet", z).epochs for z in (1, 3, 4, 32)] == [8, 8, 5, 5]
    assert scheme_options(o, "end-to-end", 2).epochs == 8
    assert scheme_options(o, "task-agnostic", 1).epochs == 5  # the VAE sends scalars
    assert scheme_options(train_options("mnist", message="scalar"), "tasknet", 1).epochs == 5
    assert scheme_options(train_options("mnist", message="categorical"), "tasknet", 32).epochs == 8
    assert scheme_options(train_options("mnist", epochs=3), "tasknet", 1).epochs == 3
    assert scheme_options(train_options("mnist", epochs=3, categorical_epochs=4), "tasknet", 1).epochs == 4
    cfg = _point_config("mnist", "tasknet", 3, 0.01, None, o)
    assert cfg["epochs"] == 8 and "categorical_epochs" not in cfg
    with pytest.raises(UserError, match="categorical epochs"):
        train_options("mnist", categorical_epochs=0)


def test_weighted_objective_matches_eq_1():
    x, x_hat = torch.rand(4, 1, 2, 2), torch.rand(4, 1, 2, 2)
    y, y_hat = torch.randn(4, 10), torch.randn(4, 10)
    kl = torch.tensor(0.25)
    lam = 0.3
    got = objective(get_scheme("tasknet"), "classification", lam, x=x, x_hat=x_hat, y=y, y_hat=y_hat, kl=kl)
    want = task_loss("classification", y, y_hat) + lam * recon_loss_sum(x, x_hat)
    assert float(got) == pytest.approx(float(want))
    agn = objective(get_scheme("task-agnostic"), "classification", lam, x=x, x_hat=x_hat, y=y, y_hat=None, kl=kl)
    assert float(agn) == pytest.approx(float(recon_loss_sum(x, x_hat) + kl))


@pytest.fixture(scope="session")
def ctx(mnist_home):
    return build_context("mnist", opts=TrainOptions(limit=1000, test_limit=300), home=mnist_home,
                         log=lambda *_: None)


@pytest.fixture(scope="session")
def ctx300(mnist_home):
    """300 training digits, for the tests of when an attempt is judged or stopped (train_point trains on its
    context's slice; the ``limit`` of the options it is given does not cut it again)."""
    return build_context("mnist", opts=TrainOptions(limit=300, test_limit=300), home=mnist_home,
                         log=lambda *_: None)


@pytest.mark.parametrize("scheme", ["tasknet", "task-aware", "end-to-end", "task-agnostic"])
def test_each_scheme_trains_only_its_parameters(ctx, tmp_path, scheme):
    before = state_dict_sha256(ctx.suffix)
    opts = TrainOptions(epochs=1, limit=1000, max_restarts=0, progress=False)
    m = train_point(ctx, scheme, 4, 0.01, tmp_path, opts, log=lambda *_: None)
    # The frozen task network's bytes never change, whatever the scheme (end-to-end trains a copy).
    assert state_dict_sha256(ctx.suffix) == before
    ckpt = torch.load(tmp_path / "codec.pt", weights_only=True)
    if SCHEMES[scheme].trains_task:
        trained = {k: v for k, v in ckpt["task"].items() if v.dtype.is_floating_point}
        orig = ctx.suffix.state_dict()
        assert any(not torch.equal(v, orig[k]) for k, v in trained.items()), "end-to-end must update f"
    else:
        assert "task" not in ckpt
    for k in REQUIRED:
        assert k in m, k
    assert m["payload_bytes"] == 4 and m["payload_bytes_float32"] == 16
    # The reported accuracy is that of the bytes: robot side -> int8 message -> server side, rebuilt from
    # the checkpoint alone (the variational codec sends its mean).
    codec = Codec.from_config(ckpt["codec_config"])
    codec.load_state_dict(ckpt["codec"])
    suffix = ctx.suffix
    if SCHEMES[scheme].trains_task:
        import copy

        suffix = copy.deepcopy(ctx.suffix)
        suffix.load_state_dict(ckpt["task"])
    robot, server = RobotSide(codec.encoder).eval(), ServerSide(codec.decoder, suffix).eval()
    x, y = ctx.data.test.x, ctx.data.test.y
    with torch.no_grad():
        pred = server(to_message(robot(torch.as_tensor(x)), robot.message)).argmax(1).numpy()
    assert m["test_accuracy"] == pytest.approx(float(np.mean(pred == y)), abs=0.01)  # folded norms may flip one


def test_uncompressed_reference_is_f_on_x(ctx, tmp_path):
    m = train_point(ctx, "uncompressed", None, 0.0, tmp_path, TrainOptions(), log=lambda *_: None)
    from tasknet_edge.models.store import predict_logits

    pred = predict_logits(ctx.task_model, ctx.data.test.x).argmax(1).numpy()
    assert m["test_accuracy"] == pytest.approx(float(np.mean(pred == ctx.data.test.y)))
    assert m["test_accuracy"] == pytest.approx(ctx.task_info["test_accuracy"], abs=0.05)  # a slice of f's test
    assert m["payload_bytes"] == 784 and m["z"] is None


def test_training_at_a_cut_uses_cached_features(mnist_home, tmp_path):
    """Split mode: the codec compresses the prefix's feature map; uncompressed at a cut equals f on x."""
    out = tmp_path / "cut"
    opts = TrainOptions(epochs=1, limit=600, test_limit=200, max_restarts=0, progress=False)
    res = sweep("mnist", ["tasknet", "uncompressed"], [4], [0.01], out, cut="stage1", opts=opts, home=mnist_home,
                log=lambda *_: None)
    by = {r["scheme"]: r for r in res}
    assert by["tasknet"]["cut"] == "stage1" and by["tasknet"]["payload_bytes"] == 4
    plain = sweep("mnist", ["uncompressed"], [4], [0.01], tmp_path / "plain", opts=opts, home=mnist_home,
                  log=lambda *_: None)
    assert by["uncompressed"]["test_accuracy"] == pytest.approx(plain[0]["test_accuracy"])
    assert list((mnist_home / "cache" / "mnist").glob("features-stage1-*.npy")), "prefix features are cached"
    ckpt = torch.load(out / "tasknet_z4_lam0.01_cutstage1" / "codec.pt", weights_only=True)
    assert ckpt["in_shape"] == [16, 14, 14]


def test_stuck_run_is_detected_and_restarted(ctx, tmp_path, monkeypatch):
    """A run whose codec sits at chance is restarted with a new seed, and the metrics say so."""
    import tasknet_edge.train.point as tr

    calls = []
    real = tr._train_once

    def first_stuck(*a, **k):
        codec, net, info = real(*a, **k)
        calls.append(a[5])  # seed
        return codec, net, {**info, "stuck": len(calls) == 1}

    monkeypatch.setattr(tr, "_train_once", first_stuck)
    m = train_point(ctx, "tasknet", 2, 0.01, tmp_path, TrainOptions(epochs=1, limit=1000, max_restarts=2,
                                                                    progress=False), log=lambda *_: None)
    assert calls == [0, 1000]
    assert m["restarts"] == 1 and m["recovered"] is True
    assert "stuck" in m["restart_reasons"][0]


def test_stuck_is_judged_only_after_the_first_30_percent_of_epochs(ctx300, tmp_path, monkeypatch):
    """A slow starter is not cut off in its warm-up: with 4 epochs the first verdict comes after epoch 2."""
    import tasknet_edge.train.point as tr

    judged: list[int] = []
    real_eval = tr.evaluate

    def counting_eval(*a, **k):
        judged.append(len(judged) + 1)
        return real_eval(*a, **k)

    monkeypatch.setattr(tr, "evaluate", counting_eval)
    import tasknet_edge.train.restarts as rs

    monkeypatch.setattr(rs, "chance_threshold", lambda _n: 2.0)  # every accuracy is "near chance"
    opts = TrainOptions(epochs=4, limit=300, progress=False, warmup_steps=0)
    _, _, info = tr._train_once(ctx300, get_scheme("tasknet"), 2, 0.01, opts, 0, 3e-3, tmp_path, lambda *_: None)
    assert info["stuck"] and len(info["history"]) == 2  # epochs 1 and 2 ran; the verdict came after epoch 2


def test_sweep_writes_results_and_resumes(mnist_home, tmp_path):
    out = tmp_path / "sweep"
    # no restarts: a point left at chance by one epoch is recorded as it is (restarts have tests of their own)
    opts = TrainOptions(epochs=1, limit=1200, test_limit=400, max_restarts=0, progress=False)
    logs: list[str] = []
    res = sweep("mnist", ["tasknet", "uncompressed"], [2, 3], [0.01], out, opts=opts, home=mnist_home,
                log=logs.append)
    assert len(res) == 3
    for name in ("tasknet_z2_lam0.01", "tasknet_z3_lam0.01", "uncompressed"):
        m = json.loads((out / name / "metrics.json").read_text())
        man = json.loads((out / name / "manifest.json").read_text())
        assert man["config"]["recipe"] == "mnist" and "torch" in man["versions"]
        assert man["inputs"]["task_model"] and man["inputs"]["data"]
        for k in REQUIRED:
            assert k in m
    for f in ("results.csv", "results.json", "results.png"):
        assert (out / f).stat().st_size > 0
    assert (out / "results.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    logs.clear()
    again = sweep("mnist", ["tasknet", "uncompressed"], [2, 3], [0.01], out, opts=opts, home=mnist_home,
                  log=logs.append)
    assert sum("skipped" in line for line in logs) == 3
    assert [r["test_accuracy"] for r in again] == [r["test_accuracy"] for r in res]
    assert not list(out.rglob("*.tmp")) and not list(out.rglob("last.pt"))


def test_parallel_sweep_gives_the_sequential_results(mnist_home, pool_sweep, tmp_path):
    """jobs=2 (the shared pool sweep) trains the same points (same seeds, one thread each) as jobs=1, chain
    order kept."""
    seq = sweep("mnist", ["tasknet", "task-agnostic", "uncompressed"], [2, 3], [0.01], tmp_path / "a",
                opts=pool_sweep["opts"], home=mnist_home, log=lambda *_: None)
    par, logs = pool_sweep["results"], pool_sweep["logs"]
    assert [(r["scheme"], r["z"]) for r in par] == [(r["scheme"], r["z"]) for r in seq]
    for a, b in zip(seq, par, strict=True):
        assert a["test_accuracy"] == pytest.approx(b["test_accuracy"], abs=0.02)
    # a larger Z of a chain starts after the smaller one finished (the restart rule needs it), or says it
    # starts speculatively (judged by the rule when the smaller one is)
    start = next(i for i, line in enumerate(logs) if "tasknet_z3" in line and "started" in line)
    done = [i for i, line in enumerate(logs) if "tasknet_z2_lam0.01:" in line]
    assert done and (start > done[0] or "speculatively" in logs[start])
    summary = pool_sweep["summary"]
    assert summary["jobs"] == 2 and summary["peak_rss_mib_worker"] > 0


class TimedExecutor:
    """Points "train" for a fixed time per scheme on threads, with the accuracy a test gives each attempt."""

    def __init__(self, slots: int, seconds: dict[str, float], accuracy):
        from concurrent.futures import ThreadPoolExecutor

        self.slots, self.seconds, self.accuracy = slots, seconds, accuracy
        self.pool = ThreadPoolExecutor(slots)
        self.jobs: list[tuple[str, object]] = []

    def submit(self, p, run_dir, job):
        import time

        self.jobs.append((p.name, job))

        def train():
            time.sleep(self.seconds[p.scheme.name])
            attempts = [*job.prior_attempts, {"valid": {"accuracy": self.accuracy(p, job)}, "reason": None}]
            run_dir.mkdir(parents=True, exist_ok=True)
            m = {"attempts": attempts, "chosen_attempt": len(attempts) - 1, "test_accuracy": 0.0, "recon_loss": 0.0,
                 "train_seconds": 0.0, "restarts": len(attempts) - 1}
            return {**m, "floor_pending": True} if job.speculative else m

        return self.pool.submit(train)

    def close(self):
        self.pool.shutdown()


@pytest.mark.parametrize("refused", [False, True])
def test_a_chain_that_sets_the_pace_starts_its_next_z_speculatively(tmp_path, refused):
    """With two slots, tasknet's chain (3x the work of task-agnostic's) starts Z = 3 before Z = 1 finished,
    instead of leaving a slot idle; the restart rule then judges it against Z = 1, and a refused start trains
    again with its attempt counted."""
    from tasknet_edge.train.sweep import plan_points, schedule

    plan = plan_points([get_scheme("tasknet"), get_scheme("task-agnostic")], [1, 3], [0.01], [None], "scalar")
    opts = TrainOptions(epochs=3, max_restarts=2, message="scalar")
    done: dict[int, dict] = {}

    def floor_for(i):
        prev = [done[j]["attempts"][done[j]["chosen_attempt"]]["valid"]["accuracy"] for j, q in enumerate(plan)
                if j in done and q.chain == plan[i].chain and q.z < plan[i].z and q.scheme.uses_task]
        return max(prev) if prev else None

    def accuracy(p, job):
        return 0.5 if (refused and p.z == 3 and p.scheme.name == "tasknet" and job.speculative) else 0.9

    ex = TimedExecutor(2, {"tasknet": 0.6, "task-agnostic": 0.2}, accuracy)
    logs: list[str] = []
    schedule(plan, list(range(len(plan))), ex, opts, floor_for, lambda i, m: done.__setitem__(i, m), tmp_path,
             logs.append)
    ex.close()
    names = [n for n, _ in ex.jobs]
    assert names[:3] == ["tasknet_z1_lam0.01", "task-agnostic_z1_lam0.01", "tasknet_z3_lam0.01"], names
    assert ex.jobs[2][1].speculative and "speculatively" in logs[2]
    assert sorted(done) == [0, 1, 2, 3]
    t3 = done[1]
    assert "floor_pending" not in t3
    if refused:
        assert names.count("tasknet_z3_lam0.01") == 2
        again = [j for n, j in ex.jobs if n == "tasknet_z3_lam0.01"][1]
        assert not again.speculative and again.floor == 0.9 and len(again.prior_attempts) == 1
        assert "below a smaller Z" in again.prior_attempts[0]["reason"]
        assert t3["restarts"] == 1 and any("training again" in line for line in logs)
    else:
        assert names.count("tasknet_z3_lam0.01") == 1 and t3["speculative_start"] == {"floor": 0.9, "accepted": True}
        assert json.loads((tmp_path / "tasknet_z3_lam0.01" / "metrics.json").read_text())["speculative_start"]


def test_a_refining_point_waits_for_its_one_byte_point_and_is_told_where_it_is(tmp_path):
    """Categorical bytes (auto at Z <= 3): tasknet Z = 3 refines Z = 1, so it never starts before Z = 1 is
    finished (no speculative start), and its job names Z = 1's run directory; task-agnostic refines nothing."""
    from tasknet_edge.train.sweep import one_byte_point, plan_points, schedule

    plan = plan_points([get_scheme("tasknet"), get_scheme("task-agnostic")], [1, 3], [0.01], [None])
    assert [p.refines for p in plan] == [False, True, False, False]
    assert one_byte_point(plan, 1) == 0 and one_byte_point(plan, 0) is None
    # Z = 3 asked alone: its chain gains the Z = 1 point it refines
    alone = plan_points([get_scheme("tasknet")], [3], [0.01], [None])
    assert [(p.z, p.refines) for p in alone] == [(1, False), (3, True)]
    assert [p.z for p in plan_points([get_scheme("tasknet")], [4, 8], [0.01], [None])] == [4, 8]  # scalar: none
    assert not any(p.refines for p in plan_points([get_scheme("tasknet")], [2, 3], [0.01], [None]))  # as asked
    ex = TimedExecutor(2, {"tasknet": 0.6, "task-agnostic": 0.2}, lambda p, job: 0.9)
    logs: list[str] = []
    schedule(plan, list(range(len(plan))), ex, TrainOptions(epochs=3), lambda i: None, lambda i, m: None,
             tmp_path, logs.append)
    ex.close()
    jobs = dict(ex.jobs)
    assert not jobs["tasknet_z3_lam0.01"].speculative and not any("speculatively" in line for line in logs)
    assert jobs["tasknet_z3_lam0.01"].refine_from == tmp_path / "tasknet_z1_lam0.01"
    assert jobs["tasknet_z1_lam0.01"].refine_from is None and jobs["task-agnostic_z3_lam0.01"].refine_from is None


def test_sweep_over_several_cuts_in_parallel(mnist_home, tmp_path):
    opts = TrainOptions(epochs=1, limit=600, test_limit=200, max_restarts=0, progress=False)
    res = sweep("mnist", ["task-aware", "uncompressed"], [4], [0.01], tmp_path, cut=["stem", "stage1"], jobs=2,
                opts=opts, home=mnist_home, log=lambda *_: None)
    assert [(r["scheme"], r["cut"]) for r in res] == [("task-aware", "stem"), ("uncompressed", "stem"),
                                                      ("task-aware", "stage1"), ("uncompressed", "stage1")]
    assert (tmp_path / "task-aware_z4_lam0_cutstage1" / "metrics.json").is_file()
    assert res[1]["test_accuracy"] == res[3]["test_accuracy"]  # f on x, whichever side of the cut


@pytest.mark.parametrize("depth", [1, 2])
def test_batch_norm_codec_folds_for_the_robot(depth):
    c = Codec((1, 28, 28), 3, norm=True, out_activation="sigmoid", depth=depth)
    n_convs = sum(isinstance(m, torch.nn.Conv2d) for m in c.encoder.modules())
    assert n_convs == 2 * depth and Codec.from_config(c.config).config == c.config
    assert ("depth" in c.config) == (depth != 1)  # earlier codecs' configs (and hashes) unchanged
    c.train()
    for _ in range(3):
        c(torch.rand(32, 1, 28, 28))
    c.eval()
    x = torch.rand(6, 1, 28, 28)
    enc = c.encoder.fold()
    assert not any(isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)) for m in enc.modules())
    assert torch.allclose(enc(x), c.encoder(x), atol=1e-5)


def test_interrupted_point_resumes_from_its_epoch_checkpoint(ctx, tmp_path, monkeypatch):
    import tasknet_edge.train.point as tr

    opts = TrainOptions(epochs=2, limit=1000, max_restarts=0, progress=False)
    scheme = get_scheme("tasknet")
    real_eval, calls = tr.evaluate, []

    def interrupt_after_first_epoch(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_eval(*a, **k)

    monkeypatch.setattr(tr, "evaluate", interrupt_after_first_epoch)
    monkeypatch.setattr(tr, "is_stuck", lambda *a: False)  # a tiny slice may sit near chance after one epoch
    with pytest.raises(KeyboardInterrupt):
        tr._train_once(ctx, scheme, 3, 0.01, opts, 0, 2e-3, tmp_path, lambda *_: None)
    assert torch.load(tmp_path / "last.pt", weights_only=True)["epoch"] == 1
    monkeypatch.setattr(tr, "evaluate", real_eval)
    logs: list[str] = []
    _, _, info = tr._train_once(ctx, scheme, 3, 0.01, opts, 0, 2e-3, tmp_path, logs.append)
    assert any("resuming from epoch 1" in line for line in logs)
    assert [h["epoch"] for h in info["history"]] == [1, 2]


def test_idx_directory_round_trip(tmp_path):
    import gzip
    import struct

    from tasknet_edge.data.idx import load_idx_dir

    rng = np.random.default_rng(0)

    def write(name, arr):
        dims = arr.shape
        head = bytes([0, 0, 0x08, len(dims)]) + struct.pack(f">{len(dims)}I", *dims)
        with gzip.open(tmp_path / f"{name}.gz", "wb") as f:
            f.write(head + arr.astype(np.uint8).tobytes())

    xtr = rng.integers(0, 256, (100, 28, 28))
    write("train-images-idx3-ubyte", xtr)
    write("train-labels-idx1-ubyte", rng.integers(0, 10, 100))
    write("t10k-images-idx3-ubyte", rng.integers(0, 256, (30, 28, 28)))
    write("t10k-labels-idx1-ubyte", rng.integers(0, 10, 30))
    s = load_idx_dir(tmp_path)
    assert s.train.x.shape == (80, 1, 28, 28) and s.valid.x.shape == (20, 1, 28, 28) and len(s.test) == 30
    assert np.allclose(s.train.x[0, 0], xtr[0] / 255.0)


def test_early_stopping_counts_evaluations_without_a_better_score_and_restores_the_best():
    from tasknet_edge.train.early_stop import EarlyStopping

    net = torch.nn.Linear(2, 1)
    stopper = EarlyStopping(2, {"net": net})
    stops = []
    for epoch, acc in enumerate([0.5, 0.7, 0.6, 0.7, 0.65], start=1):
        with torch.no_grad():
            net.weight.fill_(epoch)
        stops.append(stopper.update(epoch, {"accuracy": acc, "task_loss": 1.0}))
    # 0.7 again at epoch 4 is no better (the same accuracy and loss): the second evaluation without gain stops
    assert stops == [False, False, False, True, True] and stopper.best_epoch == 2
    stopper.restore()
    assert float(net.weight[0, 0].detach()) == 2.0
    assert not EarlyStopping(None, {"net": net}).update(1, {"accuracy": 0.1, "task_loss": 1.0})
    # a reconstruction-only codec is scored by its reconstruction, not by the accuracy f reads from it
    from tasknet_edge.train.early_stop import reconstruction_score

    recon = EarlyStopping(1, {"net": net}, reconstruction_score)
    assert not recon.update(1, {"accuracy": 0.5, "task_loss": 1.0, "recon_loss": 0.03})
    assert not recon.update(2, {"accuracy": 0.4, "task_loss": 1.1, "recon_loss": 0.02})
    assert recon.update(3, {"accuracy": 0.6, "task_loss": 0.9, "recon_loss": 0.025}) and recon.best_epoch == 2
    off = EarlyStopping(0, {"net": net})
    assert not any(off.update(e, {"accuracy": 0.1, "task_loss": 1.0}) for e in range(1, 5))


def test_a_point_stops_on_a_validation_plateau_and_keeps_its_best_evaluation(ctx300, tmp_path, monkeypatch):
    """With patience 2 and validation accuracy peaking at epoch 2, the attempt ends after epoch 4 and returns
    the codec exactly as it was evaluated at epoch 2 (not the last one)."""
    import copy

    import tasknet_edge.train.point as tr

    scripted, states = [0.3, 0.6, 0.55, 0.5, 0.7, 0.8], []
    real_eval = tr.evaluate

    def plateau_eval(c, codec, net, split, **k):
        res = real_eval(c, codec, net, split, **k)
        if split == "valid" and k.get("limit"):  # the per-epoch evaluation
            states.append(copy.deepcopy(codec.state_dict()))
            res["accuracy"] = scripted[len(states) - 1]
        return res

    monkeypatch.setattr(tr, "evaluate", plateau_eval)
    monkeypatch.setattr(tr, "is_stuck", lambda *a: False)
    opts = TrainOptions(epochs=6, limit=300, progress=False, warmup_steps=0, patience=2)
    codec, _, info = tr._train_once(ctx300, get_scheme("tasknet"), 2, 0.01, opts, 0, 3e-3, tmp_path, lambda *_: None)
    assert [h["epoch"] for h in info["history"]] == [1, 2, 3, 4]
    assert info["best_epoch"] == 2 and info["epochs_run"] == 4 and info["patience"] == 2
    kept = codec.state_dict()
    assert all(torch.equal(kept[k], states[1][k]) for k in kept)
    assert not all(torch.equal(kept[k], states[3][k]) for k in kept)
    states.clear()
    m = train_point(ctx300, "tasknet", 2, 0.01, tmp_path / "point", opts, log=lambda *_: None)
    assert m["steps_run"] < m["steps"] and m["best_epoch"] is not None


def test_patience_is_validated_and_off_by_default_for_built_in_recipes():
    from tasknet_edge.errors import UserError
    from tasknet_edge.train.points import train_options

    assert train_options("mnist").patience is None
    with pytest.raises(UserError, match="patience"):
        TrainOptions(patience=-1).validate()
    TrainOptions(patience=0).validate()  # off


def test_a_plateau_at_chance_is_judged_stuck_however_early_it_stops(ctx300, tmp_path, monkeypatch):
    """Early stopping must not turn a failure into a result: a point whose validation accuracy sits at
    chance stops on its plateau before 30% of its epochs, and is judged stuck there."""
    import tasknet_edge.train.point as tr

    real_eval = tr.evaluate

    def chance(c, codec, net, split, **k):
        res = real_eval(c, codec, net, split, **k)
        return {**res, "accuracy": 0.1, "task_loss": 2.3} if split == "valid" and k.get("limit") else res

    monkeypatch.setattr(tr, "evaluate", chance)
    opts = TrainOptions(epochs=20, limit=300, progress=False, warmup_steps=0, patience=2)
    _, _, info = tr._train_once(ctx300, get_scheme("tasknet"), 2, 0.01, opts, 0, 3e-3, tmp_path, lambda *_: None)
    assert len(info["history"]) == 3 and info["stuck"]


def test_a_partial_run_resumed_gives_the_uninterrupted_point(ctx, tmp_path, monkeypatch):
    """Successive halving's short rungs: a point stopped part-way into its budget (until_steps) keeps its
    epoch checkpoint, and going on from it gives the very weights of one uninterrupted run, the seconds of
    both parts counted."""
    import tasknet_edge.train.point as tr
    from tasknet_edge.train.sweep import PARTIAL_FILE, Job, Point, run_point

    monkeypatch.setattr(tr, "is_stuck", lambda *a: False)  # a tiny slice may sit near chance early on
    opts = TrainOptions(epochs=3, limit=1000, max_restarts=0, progress=False)
    p = Point(get_scheme("tasknet"), 0.01, 3, None)
    quiet = lambda *_: None  # noqa: E731
    straight = run_point(ctx, ctx.recipe, p, opts, tmp_path / "straight", Job(), quiet)
    part = run_point(ctx, ctx.recipe, p, opts, tmp_path / "split", Job(until_steps=8), quiet)
    assert part["partial"] and part["until_epoch"] == 1 and len(part["history"]) == 1
    assert (tmp_path / "split" / PARTIAL_FILE).is_file() and (tmp_path / "split" / "last.pt").is_file()
    assert not (tmp_path / "split" / "metrics.json").exists()  # not finished: a sweep trains it on
    again = run_point(ctx, ctx.recipe, p, opts, tmp_path / "split", Job(until_steps=8), quiet)
    assert again["history"] == part["history"] and again["train_seconds"] >= part["train_seconds"]
    full = run_point(ctx, ctx.recipe, p, opts, tmp_path / "split", Job(), quiet)
    assert full["codec_sha256"] == straight["codec_sha256"] and full["history"] == straight["history"]
    assert full["train_seconds"] > part["train_seconds"] and full["train_cpu_seconds"] > 0
    assert not (tmp_path / "split" / PARTIAL_FILE).exists() and not (tmp_path / "split" / "last.pt").exists()
