"""Bring your own network and data: recipe files (TOML, Python), plugins, the data loaders, the identity of
a stored task model, a network that is trained already, and the sensor recipe written on that interface."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from filelock import FileLock
from tasknet_edge.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
RESNET = ROOT / "examples" / "small_resnet.py"


def run(*args: str, env: dict | None = None):
    return CliRunner().invoke(main, list(args), catch_exceptions=False, env=env)


def assert_clean_error(res, *needles: str) -> None:
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = res.output.strip().splitlines()
    assert lines[-1].startswith("error: ") and sum(ln.startswith("error") for ln in lines) == 1, res.output
    for n in needles:
        assert n in lines[-1], res.output


def toy_images(n: int, seed: int, size: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Two classes a tiny CNN tells apart in one epoch: a bright top half or a bright bottom half."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, 2, n)
    x = rng.random((n, 1, size, size), dtype=np.float32) * 0.3
    half = size // 2
    for i, c in enumerate(y):
        x[i, 0, :half] += 0.7 * (c == 0)
        x[i, 0, half:] += 0.7 * (c == 1)
    return x, y.astype(np.int64)


RECIPE_TOML = """
[recipe]
name = "toy"
display_name = "Toy halves"
num_classes = 2

[model]
build = "small_resnet.py:small_resnet"
args = {{ in_channels = 1, num_classes = 2, widths = [4, 8, 8] }}
cuts = ["layer1"]
{weights}
[data]
format = "npz"
path = "toy.npz"
name = "toy-halves"
input_shape = [1, 12, 12]
split = {{ valid = 0.2, test = 0.2, seed = 3 }}

[pretrain]
epochs = 3
lr = 0.01
batch_size = 32

[train]
epochs = 6
batch_size = 16

[codec]
channels = [8]
hidden = 16
"""


def make_recipe(d: Path, weights: str = "", body: str | None = None, n: int = 400) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(RESNET, d / "small_resnet.py")
    x, y = toy_images(n, 0)
    np.savez(d / "toy.npz", x=x, y=y)
    p = d / "toy.toml"
    p.write_text(body if body is not None else RECIPE_TOML.format(weights=weights))
    return p


@pytest.fixture(scope="session")
def toy(shared_tmp):
    """A user recipe (TOML + the user's own ResNet file + an .npz), pre-trained once per run, shared by every
    pytest-xdist worker behind a file lock."""
    d = shared_tmp / "toy"
    recipe, home = d / "recipe" / "toy.toml", d / "home"
    with FileLock(str(shared_tmp / "toy.lock")):
        if not (d / ".ready").is_file():
            shutil.rmtree(d, ignore_errors=True)  # a run that died half-way
            make_recipe(d / "recipe")
            res = run("pretrain", str(recipe), "--no-progress", env={"TASKNET_HOME": str(home)})
            assert res.exit_code == 0, res.output
            (d / ".ready").touch()
    return recipe, home


@pytest.mark.slow
def test_a_toml_recipe_trains_at_a_module_path_cut_exports_and_maps(toy, tmp_path):
    """A model that is neither an EfficientNet nor an nn.Sequential, cut by module path (torch.fx), trained
    at that cut, exported full-int8 and checked by the emulated Edge TPU compiler: every op mapped."""
    recipe, home = toy
    env = {"TASKNET_HOME": str(home)}
    out = tmp_path / "sweep"
    res = run("train", str(recipe), "--scheme", "tasknet", "--z", "2", "--cut", "layer1", "--out", str(out),
              "--no-progress", env=env)
    assert res.exit_code == 0, res.output
    results = json.loads((out / "results.json").read_text())
    assert results["title"] == "Toy halves on toy-halves"
    # Z = 2 asked alone refines the one-byte codec, which trains first
    assert [p["z"] for p in results["points"]] == [1, 2] and "trains first" in res.output
    point = results["points"][1]
    assert point["cut"] == "layer1" and point["test_accuracy"] > 0.8, point
    assert "uncompressed" in res.output  # the reference row
    man = json.loads((out / "tasknet_z2_lam0.007_cut" "layer1" / "manifest.json").read_text())
    assert man["config"]["recipe"] == str(recipe.resolve())
    res = run("export", str(out / "tasknet_z2_lam0.007_cutlayer1"), "--target", "edgetpu", env=env)
    assert res.exit_code == 0, res.output
    rep = json.loads((out / "tasknet_z2_lam0.007_cutlayer1" / "export_edgetpu" / "export.json").read_text())
    assert rep["robot_full_integer"]
    assert rep["ops_on_edgetpu"] == rep["ops_total"] > 3, rep["edgetpu_check"]
    assert abs(rep["int8_test_accuracy"] - rep["float_test_accuracy"]) <= 0.05


@pytest.fixture(scope="session")
def toy_programs(toy, tmp_path_factory) -> dict[str, Path]:
    """The toy's trained network saved once as a torch.export program and as TorchScript (tracing a
    torch.export program costs about a CPU second each time; six tests start from one)."""
    recipe, home = toy
    (weights,) = (home / "models" / "toy").glob("*/task_model.pt")
    sys.path.insert(0, str(RESNET.parent))
    try:
        from small_resnet import small_resnet
    finally:
        sys.path.pop(0)
    net = small_resnet(1, 2, [4, 8, 8])
    net.load_state_dict(torch.load(weights, weights_only=True)["state_dict"])
    net.eval()
    d = tmp_path_factory.mktemp("toy_programs")
    ep = torch.export.export(net, (torch.zeros(4, 1, 12, 12),), dynamic_shapes=({0: torch.export.Dim("batch")},))
    torch.export.save(ep, d / "net.pt2")
    torch.jit.save(torch.jit.script(net), d / "net.pt")
    return {"export": d / "net.pt2", "torchscript": d / "net.pt"}


def _program_recipe(toy, programs: dict[str, Path], d: Path, kind: str, cuts: str) -> Path:
    """The toy recipe with its trained network saved as a program (no source file beside it)."""
    recipe, _home = toy
    d.mkdir(parents=True)
    program = programs[kind].name
    shutil.copy(programs[kind], d / program)
    shutil.copy(recipe.parent / "toy.npz", d / "toy.npz")
    body = RECIPE_TOML.format(weights="").replace('build = "small_resnet.py:small_resnet"', f'program = "{program}"')
    body = body.replace("args = { in_channels = 1, num_classes = 2, widths = [4, 8, 8] }\n", "")
    p = d / "toy.toml"
    p.write_text(body.replace('cuts = ["layer1"]', f"cuts = {cuts}"))
    return p


def test_a_torch_export_program_is_measured_cut_by_module_path_trained_and_exported(toy, toy_programs, tmp_path):
    """A network given only as a torch.export program: measured (not pre-trained), cut at a module path read
    from the program's own op metadata, trained there, exported full-int8 and mapped (emulated)."""
    recipe = _program_recipe(toy, toy_programs, tmp_path / "prog", "export", '"auto"')
    env = {"TASKNET_HOME": str(tmp_path / "home")}
    res = run("recipes", "show", str(recipe), "--resolve", env=env)
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["cuts"] == ["conv", "bn", "layer1", "layer2"]
    out = tmp_path / "sweep"
    res = run("train", str(recipe), "--scheme", "tasknet", "--z", "2", "--cut", "layer1", "--out", str(out),
              "--no-progress", env=env)
    assert res.exit_code == 0, res.output
    assert "measured, not trained" in res.output
    point = json.loads((out / "results.json").read_text())["points"][-1]
    assert point["z"] == 2 and point["cut"] == "layer1" and point["test_accuracy"] > 0.8, point
    assert point["uncompressed_test_accuracy"] > 0.8
    (rec,) = (tmp_path / "home" / "models" / "toy").glob("*/task_model.json")
    info = json.loads(rec.read_text())
    assert info["identity"]["weights_sha256"] == info["adopted_from"]["sha256"]
    assert json.loads(info["identity"]["architecture"])["program"] == "export"
    run_dir = out / "tasknet_z2_lam0.007_cutlayer1"
    res = run("export", str(run_dir), "--target", "edgetpu", env=env)
    assert res.exit_code == 0, res.output
    rep = json.loads((run_dir / "export_edgetpu" / "export.json").read_text())
    assert rep["ops_on_edgetpu"] == rep["ops_total"] > 3, rep["edgetpu_check"]
    assert abs(rep["int8_test_accuracy"] - rep["float_test_accuracy"]) <= 0.05


def test_a_torchscript_program_runs_whole_on_the_server(toy, toy_programs, tmp_path):
    """TorchScript cannot be cut: the codec codes the input and the whole program runs on the server (and in
    the server's ONNX); asking for a cut is one line."""
    recipe = _program_recipe(toy, toy_programs, tmp_path / "ts", "torchscript", "[]")
    env = {"TASKNET_HOME": str(tmp_path / "home")}
    out = tmp_path / "sweep"
    res = run("train", str(recipe), "--scheme", "tasknet", "--z", "4", "--epochs", "10", "--out", str(out),
              "--no-progress", env=env)
    assert res.exit_code == 0, res.output
    (point,) = json.loads((out / "results.json").read_text())["points"]
    assert point["cut"] is None and point["test_accuracy"] > 0.8, point
    res = run("export", str(out / "tasknet_z4_lam0.007"), "--target", "edgetpu", env=env)
    assert res.exit_code == 0, res.output
    rep = json.loads((out / "tasknet_z4_lam0.007" / "export_edgetpu" / "export.json").read_text())
    assert rep["ops_on_edgetpu"] == rep["ops_total"], rep["edgetpu_check"]
    assert rep["server_onnx_bytes"] > 0 and rep["server_ort_vs_torch_max_abs_diff"] < 1e-3, rep
    res = run("train", str(recipe), "--z", "4", "--cut", "layer1", "--out", str(tmp_path / "o"), env=env)
    assert_clean_error(res, "cannot be cut", "torch.export")
    assert not (tmp_path / "o").exists()
    bad = recipe.read_text().replace("cuts = []", 'cuts = ["layer1"]')
    recipe.write_text(bad)
    res = run("recipes", "show", str(recipe), env=env)
    assert_clean_error(res, "TorchScript program cannot be cut")


@pytest.mark.parametrize("what", ["state-dict", "not-zip", "both", "with-weights", "fixed-batch"])
def test_a_bad_program_is_one_line(toy, toy_programs, tmp_path, what):
    recipe = _program_recipe(toy, toy_programs, tmp_path / "p", "export", '"auto"')
    body = recipe.read_text()
    needles = {"state-dict": ["neither a TorchScript nor a torch.export"], "not-zip": ["not a saved program"],
               "both": ["exactly one of 'build'", "not both"], "with-weights": ["drop 'weights'"],
               "fixed-batch": ["for a batch of 1"]}[what]
    if what == "state-dict":
        torch.save({"w": torch.zeros(2)}, tmp_path / "p" / "net.pt2")
    elif what == "not-zip":
        (tmp_path / "p" / "net.pt2").write_bytes(b"garbage")
    elif what == "both":
        body = body.replace('program = "net.pt2"', 'program = "net.pt2"\nbuild = "x.py:y"')
    elif what == "with-weights":
        body = body.replace('program = "net.pt2"', 'program = "net.pt2"\nweights = "w.pt"')
    else:
        class Fixed(torch.nn.Module):  # a reshape baked for a batch of 4
            def forward(self, x):
                return x.reshape(4, -1)[:, :2]

        torch.export.save(torch.export.export(Fixed(), (torch.zeros(4, 1, 12, 12),)), tmp_path / "p" / "net.pt2")
    recipe.write_text(body)
    home = tmp_path / "home"
    res = run("pretrain", str(recipe), env={"TASKNET_HOME": str(home)})
    assert_clean_error(res, *needles)
    assert not home.exists() or not any(home.rglob("*.pt"))


def test_the_task_model_store_is_keyed_by_data(toy, tmp_path):
    """Other data under the same recipe is another task model: refused with both hashes, never reused."""
    recipe, home = toy
    other = tmp_path / "other.npz"
    x, y = toy_images(300, 9)
    np.savez(other, x=x, y=y)
    res = run("train", str(recipe), "--z", "2", "--data-dir", str(other), "--out", str(tmp_path / "o"),
              env={"TASKNET_HOME": str(home)})
    assert_clean_error(res, "was made for data", "not this data", "tasknet pretrain")
    assert not (tmp_path / "o").exists()
    stored = json.loads(next((home / "models" / "toy").glob("*/task_model.json")).read_text())
    assert stored["data_name"] == "toy-halves" and len(stored["data_sha256"]) == 64
    assert stored["data_splits"].startswith("made: stratified by class, seed 3")


def test_a_trained_network_is_measured_not_pretrained(toy, tmp_path):
    """A recipe that gives weights needs no pre-training: 'train' measures and records them; a gate only
    with --min-accuracy, judged on the validation split."""
    recipe, home = toy
    (weights,) = (home / "models" / "toy").glob("*/task_model.pt")
    d = tmp_path / "given"
    given = make_recipe(d, weights=f'weights = "{weights}"')
    env = {"TASKNET_HOME": str(tmp_path / "fresh")}
    x, y = toy_images(300, 4)
    np.savez(tmp_path / "flipped.npz", x=x, y=1 - y)  # data this network gets wrong
    res = run("pretrain", str(given), "--data-dir", str(tmp_path / "flipped.npz"), "--min-accuracy", "0.5", env=env)
    assert_clean_error(res, "validation accuracy", "below --min-accuracy 0.5")
    res = run("train", str(given), "--z", "2", "--epochs", "1", "--out", str(tmp_path / "o"), "--no-progress", env=env)
    assert res.exit_code == 0, res.output
    assert "measured, not trained" in res.output
    (rec,) = (tmp_path / "fresh" / "models" / "toy").glob("*/task_model.json")
    info = json.loads(rec.read_text())
    assert info["adopted_from"]["sha256"] and info["identity"]["weights_sha256"] == info["adopted_from"]["sha256"]


def test_a_python_recipe_file_and_a_plugin_work_like_built_ins(tmp_path, monkeypatch):
    from tasknet_edge.recipes import get_recipe, list_names

    py = tmp_path / "my_recipe.py"
    py.write_text("from tasknet_edge.recipes.base import Recipe\n"
                  "class Mine(Recipe):\n    name = 'mine'\n    summary = 'a Python recipe'\n"
                  "RECIPE = Mine()\n")
    r = get_recipe(str(py))
    assert r.name == "mine" and r.ref == str(py.resolve()) and r.source.startswith("file")
    # an installed plugin: a distribution's entry point in group tasknet_edge.recipes
    site = tmp_path / "site"
    dist = site / "toyplug-1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toyplug\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[tasknet_edge.recipes]\nplugged = toyplug_mod:RECIPE\n")
    (site / "toyplug_mod.py").write_text(py.read_text().replace("'mine'", "'plugged'"))
    monkeypatch.syspath_prepend(str(site))
    assert "plugged" in list_names()
    p = get_recipe("plugged")
    assert p.name == "plugged" and p.source == "plugin toyplug" and p.ref == "plugged"
    res = run("recipes")
    assert res.exit_code == 0 and "plugged" in res.output and "plugin toyplug" in res.output
    res = run("recipes", "show", "plugged")
    assert res.exit_code == 0 and json.loads(res.output)["source"] == "plugin toyplug"
    sys.modules.pop("toyplug_mod", None)


BAD_CONFIGS = [
    ("missing-table", lambda s: s.replace("[data]", "[dta]"), ["unknown table [dta]"]),
    ("misspelt-key", lambda s: s.replace("epochs = 3", "epochz = 3"), ["unknown key 'epochz' in [pretrain]", "epochs"]),
    ("missing-build", lambda s: s.replace('build = "small_resnet.py:small_resnet"', ""), ["[model] needs exactly one of 'build'", "'program'"]),
    ("no-import", lambda s: s.replace("small_resnet.py:small_resnet", "no_such_module_xyz:build"),
     ["not allowed", "no_such_module_xyz"]),
    ("no-function", lambda s: s.replace("small_resnet.py:small_resnet", "small_resnet.py:nope"), ["no function 'nope'"]),
    ("stdlib", lambda s: s.replace("small_resnet.py:small_resnet", "os:system"), ["not allowed", "built-in"]),
    ("wrong-type", lambda s: s.replace("epochs = 3", 'epochs = "three"'), ["epochs must be an integer"]),
    ("bad-toml", lambda s: s + "\n[[[", ["not valid TOML"]),
    ("shape", lambda s: s.replace("input_shape = [1, 12, 12]", "input_shape = [1, 28, 28]"),
     ["one input is (1, 12, 12)", "input_shape (1, 28, 28)"]),
    ("weights-missing", lambda s: s.replace("[data]", 'weights = "nope.pt"\n[data]'), ["weights file", "does not exist"]),
]


@pytest.mark.parametrize("name,edit,needles", BAD_CONFIGS, ids=[b[0] for b in BAD_CONFIGS])
def test_a_bad_recipe_is_one_line_and_writes_nothing(tmp_path, name, edit, needles):
    recipe = make_recipe(tmp_path / "r", body=edit(RECIPE_TOML.format(weights="")))
    home = tmp_path / "home"
    res = run("pretrain", str(recipe), env={"TASKNET_HOME": str(home)})
    assert_clean_error(res, *needles)
    assert not home.exists() or not any(home.rglob("*.pt"))


def test_weights_that_do_not_fit_are_refused(tmp_path):
    sys.path.insert(0, str(RESNET.parent))
    try:
        from small_resnet import small_resnet
    finally:
        sys.path.pop(0)
    torch.save({"state_dict": small_resnet(1, 2, [4, 8, 16]).state_dict()}, tmp_path / "other.pt")
    recipe = make_recipe(tmp_path / "r", weights=f'weights = "{tmp_path / "other.pt"}"')
    res = run("train", str(recipe), "--z", "2", "--out", str(tmp_path / "o"), env={"TASKNET_HOME": str(tmp_path / "h")})
    assert_clean_error(res, "do not fit", "Toy halves")
    assert not (tmp_path / "o").exists() and not any((tmp_path / "h").rglob("*.pt"))


def test_loaders_image_folder_csv_and_splits(tmp_path):
    from PIL import Image

    from tasknet_edge.data.user import load_user_data, stratified_split
    from tasknet_edge.errors import UserError

    # stratified and seeded: every class keeps its share, and the same seed gives the same split
    y = np.repeat(np.arange(3), [50, 30, 20])
    a, b = stratified_split(y, 0.2, 0.1, 5), stratified_split(y, 0.2, 0.1, 5)
    assert all(np.array_equal(a[s], b[s]) for s in a)
    assert np.bincount(y[a["valid"]]).tolist() == [10, 6, 4]
    assert sorted(np.concatenate(list(a.values())).tolist()) == list(range(100))
    # a folder of images by class
    root = tmp_path / "imgs"
    for c, v in (("rock", 30), ("sand", 220)):
        (root / c).mkdir(parents=True)
        for i in range(10):
            Image.fromarray(np.full((8, 8, 3), v + i, np.uint8)).save(root / c / f"{i}.png")
    spec = {"format": "image-folder", "split": {"valid": 0.2, "test": 0.2, "seed": 0}}
    data, classes = load_user_data(spec, root, (3, 8, 8), "t")
    assert classes == ["rock", "sand"] and len(data.train) == 12 and len(data.valid) == len(data.test) == 4
    assert data.info["class_counts"]["valid"] == [2, 2]
    (root / "sand" / "5.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match="5.png"):
        load_user_data(spec, root, (3, 8, 8), "t")
    shutil.rmtree(root / "sand")
    with pytest.raises(UserError, match="at least 2 classes"):
        load_user_data(spec, root, (3, 8, 8), "t")
    # CSV windows: a window across a label change is dropped; missing columns and NaNs are refused
    csv = tmp_path / "log.csv"
    labels = ["a"] * 8 + ["b"] * 6 + ["a"] * 10
    csv.write_text("t,s1,s2,label\n" + "".join(f"{i},{i},{-i},{lab}\n" for i, lab in enumerate(labels)))
    spec = {"format": "csv-windows", "columns": ["s1", "s2"], "classes": ["a", "b"], "window": 4,
            "split": {"valid": 0.2, "test": 0.2, "seed": 0}}
    data, _ = load_user_data(spec, csv, (2, 1, 4), "t")
    assert data.info["windows_dropped_across_label_changes"] == 1
    assert data.train.x.shape[1:] == (2, 1, 4)
    with pytest.raises(UserError, match="no column 's3'"):
        load_user_data({**spec, "columns": ["s1", "s3"]}, csv, None, "t")
    csv.write_text(csv.read_text().replace("5,5,-5", "5,,-5"))
    with pytest.raises(UserError, match="line 7"):
        load_user_data(spec, csv, (2, 1, 4), "t")
    csv.write_text(csv.read_text().replace("5,,-5", "5,nan,-5"))
    with pytest.raises(UserError, match="missing or non-finite"):
        load_user_data(spec, csv, (2, 1, 4), "t")


def test_the_sensor_simulator_is_seeded_and_physical(tmp_path):
    """Same config, same bytes; the events have the shapes the docstring promises (on average)."""
    from tasknet_edge.data import sensors

    v1, l1 = sensors.simulate_node(60, 64, seed=7)
    v2, l2 = sensors.simulate_node(60, 64, seed=7)
    assert all(np.array_equal(v1[c], v2[c]) for c in sensors.COLUMNS) and np.array_equal(l1, l2)
    w = {c: v1[c].reshape(60, 64) for c in sensors.COLUMNS}
    lab = l1.reshape(60, 64)[:, 0]
    rise = w["temperature_c"].max(1) - w["temperature_c"][:, :4].mean(1)
    jitter = np.abs(np.diff(w["humidity_pct"], axis=1)).mean(1)
    heat, tamper, normal = (lab == 2), (lab == 1), (lab == 0)
    assert rise[heat].mean() > 3 * max(rise[normal].mean(), 0.1)
    assert jitter[tamper].mean() > 3 * jitter[normal].mean()
    for col, q in sensors.QUANTUM.items():  # ADC steps
        assert np.allclose(np.round(v1[col] / q) * q, v1[col])


def test_sensor_recipe_loads_through_the_csv_loader(tmp_path, monkeypatch):
    monkeypatch.setenv("TASKNET_HOME", str(tmp_path))
    monkeypatch.setattr("tasknet_edge.data.sensors.NODES", {"train": 2, "valid": 1, "test": 1})
    monkeypatch.setattr("tasknet_edge.data.sensors.WINDOWS_PER_NODE", {"train": 30, "valid": 30, "test": 30})
    from tasknet_edge.recipes import RECIPES

    r = RECIPES["sensors"].load()
    data = r.load_data()
    assert data.train.x.shape == (60, 4, 1, 64) and data.info["format"] == "csv-windows"
    assert data.info["splits"] == "given by the files" and "SYNTHETIC" in data.name
    assert data.info["normalisation"]["kind"] == "standardize"
    assert abs(float(data.train.x.mean())) < 1e-3
    model = r.build_task_model()
    assert model(torch.as_tensor(data.valid.x[:2])).shape == (2, 3)
    assert r.cuts() == ["stem", "stage1", "stage2"]


def test_the_shipped_mnist_task_net_is_checked_and_measured(tmp_path, monkeypatch):
    """The demo's task net comes from weights `tasknet pretrain mnist` made and the package ships: their
    record's file hash and data hash are checked, then the weights are measured on the data (not trained,
    not taken on trust); damaged weights are one line."""
    from tasknet_edge.errors import UserError
    from tasknet_edge.models.store import load_task_model, shipped_task_model
    from tasknet_edge.recipes import get_recipe

    recipe = get_recipe("mnist")
    record = json.loads(recipe.shipped_weights.with_suffix(".json").read_text())
    assert record["command"].startswith("tasknet pretrain mnist") and record["seed"] == 0
    info = shipped_task_model(recipe, home=tmp_path / "home", log=lambda s: None)
    assert info["valid_accuracy"] >= 0.99 and info["valid_accuracy"] == pytest.approx(record["valid_accuracy"], abs=1e-4)
    assert info["adopted_from"]["provenance"]["command"] == record["command"]
    _, again = load_task_model(recipe, recipe.load_data(None), home=tmp_path / "home", log=lambda s: None)
    assert again["state_sha256"] == record["state_sha256"]
    bad = tmp_path / "bad" / "mnist_task_net.pt"
    bad.parent.mkdir()
    data = bytearray(recipe.shipped_weights.read_bytes())
    data[-10] ^= 0xFF
    bad.write_bytes(bytes(data))
    shutil.copy(recipe.shipped_weights.with_suffix(".json"), bad.with_suffix(".json"))
    monkeypatch.setattr(type(recipe), "shipped_weights", bad)
    with pytest.raises(UserError, match="do not match their record"):
        shipped_task_model(recipe, home=tmp_path / "other", log=lambda s: None)
    assert not (tmp_path / "other").exists()
