"""A user's own network and photos, the first hour: the split layouts data comes in, classes inferred
from the files, duplicate class names and an output width that does not match refused, failed points
marked STUCK with their own exit code, a training budget in steps, distinct automatic cut points, and
``tasknet init``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from tasknet_edge.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
RESNET = ROOT / "examples" / "small_resnet.py"


def run(*args: str, env: dict | None = None):
    return CliRunner().invoke(main, list(args), catch_exceptions=False, env=env)


def one_error_line(res, code: int = 2) -> str:
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output
    errors = [ln for ln in res.output.strip().splitlines() if ln.startswith("error")]
    assert len(errors) == 1, res.output
    return errors[0]


def photo_folders(root: Path, splits: dict[str, int], classes=("dark", "light", "mid"), size: int = 8) -> Path:
    """``root/<split>/<class>/*.png``: grey squares whose brightness is their class (n per class and split)."""
    from PIL import Image

    levels = {c: 40 + 80 * k for k, c in enumerate(classes)}
    for split, n in splits.items():
        for c in classes:
            d = root / split / c if split else root / c
            d.mkdir(parents=True, exist_ok=True)
            for i in range(n):
                Image.fromarray(np.full((size, size), levels[c] + i % 7, np.uint8)).save(d / f"{i}.png")
    return root


SPEC = {"format": "image-folder", "split": {"valid": 0.2, "test": 0.2, "seed": 1}}


@pytest.mark.parametrize("layout, made", [
    ({"train": 20, "test": 5}, ["valid"]),
    ({"train": 20, "val": 5}, ["test"]),
    ({"train": 20, "validation": 5, "test": 5}, []),
    ({"train": 20}, ["valid", "test"]),
])
def test_any_subset_of_split_folders_is_read_and_the_missing_ones_carved_from_train(tmp_path, layout, made):
    from tasknet_edge.data.layouts import split_notes
    from tasknet_edge.data.user import load_user_data

    root = photo_folders(tmp_path / "photos", layout)
    data, classes = load_user_data(SPEC, root, (1, 8, 8), "t")
    assert classes == ["dark", "light", "mid"]
    given = {"val": "valid", "validation": "valid"}
    for folder, n in layout.items():  # a split the files give is exactly its folder
        if folder != "train":
            assert len(getattr(data, given.get(folder, folder))) == 3 * n
    carved = data.info.get("splits_made", {})
    assert sorted(carved) == sorted(made)
    for s in made:  # stratified: each class gives 20% of its 20 training images (4), seeded
        assert data.info["class_counts"][s] == [4, 4, 4]
        assert carved[s]["seed"] == 1 and carved[s]["fraction_of_train"] == 0.2
    assert len(data.train) == 3 * (20 - 4 * len(made))
    notes = " ".join(split_notes(data.info))
    assert ("WARNING: no test split" in notes) == ("test" in made)
    assert ("no validation split" in notes) == ("valid" in made)
    again, _ = load_user_data(SPEC, root, (1, 8, 8), "t")
    assert np.array_equal(again.valid.x, data.valid.x) and again.sha256 == data.sha256


def test_a_layout_without_train_or_with_two_validation_folders_is_one_line(tmp_path):
    from tasknet_edge.data.user import load_user_data
    from tasknet_edge.errors import UserError

    root = photo_folders(tmp_path / "a", {"valid": 3, "test": 3})
    with pytest.raises(UserError, match="no train/ folder"):
        load_user_data(SPEC, root, (1, 8, 8), "t")
    root = photo_folders(tmp_path / "b", {"train": 5, "val": 3, "valid": 3})
    with pytest.raises(UserError, match="both"):
        load_user_data(SPEC, root, (1, 8, 8), "t")


def test_with_given_weights_validation_is_carved_from_the_test_folder(tmp_path):
    """A network trained elsewhere saw its train folder: its validation images come from the test folder
    (30% of it, stratified, seeded), the rest is the test split; split.valid_from overrides; without a
    test folder validation still comes from train, and asking for test there is one line."""
    from tasknet_edge.data.layouts import split_notes
    from tasknet_edge.data.user import load_user_data
    from tasknet_edge.errors import UserError

    root = photo_folders(tmp_path / "photos", {"train": 20, "test": 10})
    data, _ = load_user_data(SPEC, root, (1, 8, 8), "t", valid_from="test")
    made = data.info["splits_made"]["valid"]
    assert made["from"] == "test" and made["fraction_of_test"] == 0.3 and made["seed"] == 1
    assert data.info["class_counts"]["valid"] == [3, 3, 3] and data.info["class_counts"]["test"] == [7, 7, 7]
    assert len(data.train) == 60 and "valid made from test" in data.info["splits"]
    assert "held out of the test split" in " ".join(split_notes(data.info))
    whole, _ = load_user_data(SPEC, root, (1, 8, 8), "t")  # the same images, split the old way
    assert whole.sha256 != data.sha256  # other splits: no cache or stored network of the one is the other's
    assert np.isin(data.valid.x.reshape(9, -1)[:, 0], whole.test.x.reshape(30, -1)[:, 0]).all()
    back, _ = load_user_data({**SPEC, "split": {**SPEC["split"], "valid_from": "train"}}, root, (1, 8, 8), "t",
                             valid_from="test")
    assert back.info["splits_made"]["valid"]["from"] == "train" and len(back.test) == 30
    flat = photo_folders(tmp_path / "only-train", {"train": 20})
    alone, _ = load_user_data(SPEC, flat, (1, 8, 8), "t", valid_from="test")
    assert alone.info["splits_made"]["valid"]["from"] == "train"
    with pytest.raises(UserError, match="needs a test split"):
        load_user_data({**SPEC, "split": {"valid_from": "test"}}, flat, (1, 8, 8), "t")
    with pytest.raises(UserError, match="valid_from must be one of train, test"):
        load_user_data({**SPEC, "split": {"valid_from": "tset"}}, root, (1, 8, 8), "t")


def test_a_recipe_with_weights_validates_on_test_images_and_says_so_in_the_metrics(tmp_path):
    import torch

    from tasknet_edge.recipes import get_recipe

    d = tmp_path / "r"
    no_weights = get_recipe(str(user_recipe(d)))
    assert no_weights.load_data().info["splits_made"]["valid"]["from"] == "train"
    torch.save(no_weights.build_task_model().state_dict(), d / "w.pt")
    (d / "mynet.toml").write_text(USER_TOML.format(width=3, extra="").replace('cuts = "auto"',
                                                                             'cuts = "auto"\nweights = "w.pt"'))
    data = get_recipe(str(d / "mynet.toml")).load_data()
    assert data.info["splits_made"]["valid"]["from"] == "test" and len(data.test) == 21


def test_npz_and_csv_layouts_carve_the_missing_splits(tmp_path):
    from tasknet_edge.data.user import load_user_data

    rng = np.random.default_rng(0)
    x, y = rng.random((60, 1, 4, 4), dtype=np.float32), np.repeat(np.arange(3), 20)
    np.savez(tmp_path / "d.npz", x_train=x[:45], y_train=y[:45], x_test=x[45:], y_test=y[45:])
    data, _ = load_user_data({"format": "npz", "split": {"valid": 0.2}}, tmp_path / "d.npz", (1, 4, 4), "t")
    assert len(data.test) == 15 and sorted(data.info["splits_made"]) == ["valid"]
    assert len(data.valid) + len(data.train) == 45
    # CSV logs in train/ and test/ folders
    for split, n in (("train", 120), ("test", 40)):
        (tmp_path / "logs" / split).mkdir(parents=True)
        labels = ["a"] * (n // 2) + ["b"] * (n // 2)
        (tmp_path / "logs" / split / "log.csv").write_text(
            "s1,label\n" + "".join(f"{i % 5},{lab}\n" for i, lab in enumerate(labels)))
    spec = {"format": "csv-windows", "columns": ["s1"], "classes": ["a", "b"], "window": 4}
    data, _ = load_user_data(spec, tmp_path / "logs", (1, 1, 4), "t")
    assert sorted(data.info["splits_made"]) == ["valid"] and len(data.test) == 10


USER_TOML = """
[recipe]
name = "mynet"
[model]
build = "small_resnet.py:small_resnet"
args = {{ num_classes = {width}, widths = [4, 8, 8] }}
cuts = "auto"
[data]
format = "image-folder"
path = "photos"
input_shape = [1, 8, 8]
{extra}
"""


def user_recipe(d: Path, width: int = 3, extra: str = "") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(RESNET, d / "small_resnet.py")
    if not (d / "photos").exists():
        photo_folders(d / "photos", {"train": 30, "test": 10})
    p = d / "mynet.toml"
    p.write_text(USER_TOML.format(width=width, extra=extra))
    return p


def test_the_class_count_is_inferred_from_the_class_folders(tmp_path):
    from tasknet_edge.recipes import get_recipe

    r = get_recipe(str(user_recipe(tmp_path)))
    assert r.num_classes == 3 and r.classes == ["dark", "light", "mid"]
    shown = json.loads(run("recipes", "show", str(tmp_path / "mynet.toml")).output)
    assert shown["num_classes"] == 3 and shown["classes"] == ["dark", "light", "mid"]


def test_duplicate_class_names_are_refused(tmp_path):
    res = run("recipes", "show", str(user_recipe(tmp_path, extra='classes = ["dark", "dark", "mid"]')))
    line = one_error_line(res)
    assert "'dark'" in line and "2 times" in line
    # a class folder left out of the list is refused too, never dropped silently
    res = run("pretrain", str(user_recipe(tmp_path, extra='classes = ["dark", "mid"]', width=2)), "--no-progress",
              env={"TASKNET_HOME": str(tmp_path / "home")})
    assert "'light' is not one of [data] classes" in one_error_line(res)


def test_an_output_width_that_is_not_the_class_count_is_one_line_naming_both(tmp_path):
    res = run("pretrain", str(user_recipe(tmp_path, width=5)), "--no-progress",
              env={"TASKNET_HOME": str(tmp_path / "home")})
    line = one_error_line(res)
    assert "outputs 5 class scores" in line and "3 classes" in line
    assert not (tmp_path / "home").exists() or not any((tmp_path / "home").rglob("*.pt"))


@pytest.fixture(scope="session")
def pretrained(tmp_path_factory):
    """The user recipe above (its ResNet, its photo folders), pre-trained once here."""
    d = tmp_path_factory.mktemp("user")
    recipe = user_recipe(d / "recipe", extra="[pretrain]\nepochs = 15\nbatch_size = 16\nlr = 0.01")
    env = {"TASKNET_HOME": str(d / "home")}
    res = run("pretrain", str(recipe), "--no-progress", env=env)
    assert res.exit_code == 0, res.output
    return recipe, env


def test_a_point_still_at_chance_after_its_restarts_is_stuck_with_its_own_exit_code(pretrained, tmp_path):
    from tasknet_edge.errors import EXIT_STUCK

    recipe, env = pretrained
    out = tmp_path / "sweep"
    res = run("train", str(recipe), "--scheme", "tasknet", "--z", "4", "--lr", "10", "--epochs", "3",
              "--max-restarts", "1", "--batch-size", "16", "--out", str(out), env=env)
    line = one_error_line(res, EXIT_STUCK)
    # not a terminal: no progress bars (carriage returns), one line per epoch instead
    assert "\r" not in res.output and "epoch 1/3: objective" in res.output
    assert EXIT_STUCK != 2
    assert "STUCK" in line and "tasknet Z=4" in line and "--lr" in line and "--steps" in line
    assert "STUCK" in res.output.split("error:")[0]  # the table row says so too
    points = json.loads((out / "results.json").read_text())
    assert points["summary"]["stuck_points"] == ["tasknet Z=4"]
    assert points["points"][0]["stuck"] is True and points["points"][0]["restarts"] == 1
    assert points["points"][0]["data_splits"].endswith("valid made from train: stratified by class, seed 0, "
                                                      "valid 0.1 of it")  # what early stopping read


def test_the_default_budget_is_steps_with_epochs_from_the_split_size(pretrained, tmp_path):
    from tasknet_edge.errors import UserError
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.train.budget import USER_TRAIN_DEFAULTS, epochs_for_steps
    from tasknet_edge.train.points import train_options

    recipe, env = pretrained
    r = get_recipe(str(recipe))
    assert train_options(r).steps == USER_TRAIN_DEFAULTS["steps"]
    # a few thousand images overfit: flipped views where they are small images, and early stopping
    assert train_options(r).augment == "auto" and train_options(r).patience == USER_TRAIN_DEFAULTS["patience"] > 0
    assert train_options(r, patience=0).patience == 0 and train_options("mnist").augment == "none"
    assert train_options(r, epochs=4).steps is None and train_options(r, epochs=4).epochs == 4
    with pytest.raises(UserError, match="not both"):
        train_options(r, epochs=4, steps=100)
    # the 2,700 training images: 22 batches of 128 an epoch, so MNIST's ~2,100 steps are 96 epochs
    assert epochs_for_steps(2100, 2700, 128) == 96 and epochs_for_steps(2100, 54000, 128) == 5
    out = tmp_path / "sweep"
    res = run("train", str(recipe), "--scheme", "tasknet", "--z", "4", "--steps", "40", "--batch-size", "16",
              "--augment", "none", "--out", str(out), env=env)
    assert res.exit_code in (0, 3), res.output
    m = json.loads((out / "tasknet_z4_lam0.02" / "metrics.json").read_text())
    assert m["epochs"] == 7 and m["steps"] == 42  # 81 training images: 6 batches of 16, 7 epochs
    assert "budget 40 steps: 7 epochs of 6 batches" in res.output


def test_auto_cuts_of_a_resnet_like_net_are_distinct_block_outputs_in_depth_order(tmp_path):
    """The stem's conv/BN/ReLU, a block's conv1 and a container's last block (the container's own output)
    are not cut points of their own; every listed point has its shape and really splits."""
    import sys

    import torch

    from tasknet_edge.split.cut import split_model
    from tasknet_edge.split.cut_points import auto_cut_points

    sys.path.insert(0, str(ROOT / "examples"))
    from usernet import build

    net = build(num_classes=8).eval()
    points = auto_cut_points(net, (1, 32, 32))
    assert [p.path for p in points] == ["stem", "layer1.0", "layer1", "layer2.0", "layer2", "layer3", "pool"]
    assert [p.shape for p in points][:4] == [(16, 32, 32), (16, 16, 16), (16, 16, 16), (32, 8, 8)]
    x = torch.rand(2, 1, 32, 32)
    for p in points:
        sp = split_model(net, p.path, (1, 32, 32))
        assert torch.allclose(sp.suffix(sp.prefix(x)), net(x), atol=1e-5)
    # the recipe file lists them, with their shapes, in 'tasknet recipes show'
    shutil.copy(ROOT / "examples" / "usernet.py", tmp_path / "usernet.py")
    photo_folders(tmp_path / "photos", {"train": 4}, size=32)
    (tmp_path / "r.toml").write_text('[recipe]\nname = "u"\n[model]\nbuild = "usernet.py:build"\nargs = '
                                     '{ num_classes = 3 }\ncuts = "auto"\n[data]\nformat = "image-folder"\npath = '
                                     '"photos"\ninput_shape = [1, 32, 32]\n')
    shown = json.loads(run("recipes", "show", str(tmp_path / "r.toml"), "--resolve").output)
    assert shown["cuts"][:3] == ["stem", "layer1.0", "layer1"] and shown["cut_shapes"]["layer2"] == [32, 8, 8]


def test_tasknet_init_writes_a_recipe_that_runs_or_refuses_in_one_line(tmp_path):
    import torch

    shutil.copy(ROOT / "examples" / "usernet.py", tmp_path / "usernet.py")
    photo_folders(tmp_path / "photos", {"train": 6, "test": 3}, size=16)
    res = run("init", "--model", str(tmp_path / "usernet.py:build"), "--data", str(tmp_path / "photos"))
    assert res.exit_code == 0, res.output
    toml = tmp_path / "usernet.toml"
    text = toml.read_text()
    assert "input_shape = [1, 16, 16]" in text and 'classes = ["dark", "light", "mid"]' in text
    assert "#   layer2       32x4x4" in text and "args = { num_classes = 3, in_channels = 1 }" in text
    assert "lambda is 1 / (values per input): 0.004 here" in text  # 1 / 256 pixels
    shown = json.loads(run("recipes", "show", str(toml), "--resolve").output)
    assert shown["num_classes"] == 3 and shown["input_shape"] == [1, 16, 16] and "layer1" in shown["cuts"]
    again = run("init", "--model", str(tmp_path / "usernet.py:build"), "--data", str(tmp_path / "photos"))
    assert "exists" in one_error_line(again)
    # weights of a network with another output width: refused, naming both numbers, nothing written
    import sys

    sys.path.insert(0, str(ROOT / "examples"))
    from usernet import build

    torch.save(build(num_classes=5).state_dict(), tmp_path / "w5.pt")
    bad = run("init", "--model", str(tmp_path / "usernet.py:build"), "--data", str(tmp_path / "photos"),
              "--weights", str(tmp_path / "w5.pt"), "--out", str(tmp_path / "bad.toml"))
    assert "do not fit" in one_error_line(bad) and not (tmp_path / "bad.toml").exists()
    torch.save(build(num_classes=3).state_dict(), tmp_path / "w3.pt")  # weights given: it saw train/
    good = run("init", "--model", str(tmp_path / "usernet.py:build"), "--data", str(tmp_path / "photos"),
               "--weights", str(tmp_path / "w3.pt"), "--out", str(tmp_path / "w3.toml"))
    assert good.exit_code == 0, good.output
    assert "valid made from test" in (tmp_path / "w3.toml").read_text() and "valid made from train" in text
    (tmp_path / "flat").mkdir()
    (tmp_path / "flat" / "a.png").write_bytes((tmp_path / "photos" / "train" / "dark" / "0.png").read_bytes())
    bad = run("init", "--model", str(tmp_path / "usernet.py:build"), "--data", str(tmp_path / "flat"),
              "--out", str(tmp_path / "flat.toml"))
    assert "no class folders" in one_error_line(bad) and not (tmp_path / "flat.toml").exists()


def test_robot_data_in_class_name_folders_is_scored_in_the_exports_label_order(tmp_path):
    from PIL import Image

    from tasknet_edge.errors import UserError
    from tasknet_edge.link.robot import load_inputs

    for name, value in (("rock", 10), ("sand", 200), ("rock", 30)):
        (tmp_path / "imgs" / name).mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((8, 8), value, np.uint8)).save(tmp_path / "imgs" / name / f"{value}.png")
    # no export classes recorded: folder names sorted, as an image-folder recipe numbers them
    x, y = load_inputs(str(tmp_path / "imgs"), "test", str(tmp_path), None)
    assert {int(a[0, 0]): int(lab) for a, lab in zip(x, y, strict=True)} == {10: 0, 30: 0, 200: 1}
    export = tmp_path / "run" / "export_edgetpu"
    export.mkdir(parents=True)
    (export / "export.json").write_text("{}")
    (export / "manifest.json").write_text(json.dumps({"config": {"classes": ["sand", "rock"]}}))
    x, y = load_inputs(str(tmp_path / "imgs"), "test", str(tmp_path / "run"), None)
    assert {int(a[0, 0]): int(lab) for a, lab in zip(x, y, strict=True)} == {10: 1, 30: 1, 200: 0}
    (tmp_path / "imgs" / "mud").mkdir()
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(tmp_path / "imgs" / "mud" / "0.png")
    with pytest.raises(UserError, match="'mud' is not a class"):
        load_inputs(str(tmp_path / "imgs"), "test", str(tmp_path / "run"), None)


def test_a_carved_validation_split_the_given_network_has_seen_is_noted():
    """Given weights trained on the whole train folder read its carved validation images better than the
    test images (first hour: 88.8% vs 81.6%): said, since validation figures then read high."""
    from tasknet_edge.models.store import seen_valid_note

    carved = {"splits_made": {"valid": {"samples": 304, "fraction_of_train": 0.1, "seed": 0}}}
    assert "likely trained on those images" in seen_valid_note(carved, 0.888, 0.816)
    assert seen_valid_note(carved, 0.82, 0.816) is None  # within noise: nothing to say
    assert seen_valid_note({"splits_made": {}}, 0.888, 0.816) is None  # a valid/ folder of its own


def test_a_recipe_file_without_a_codec_table_gets_the_image_codec_for_images_only(tmp_path):
    """Images get the wider, batch-normed codec that reads photos (see first_hour.json), its x_hat kept in
    [0, 1] by a sigmoid where the pixels are (not where the recipe standardises them); 1-D windows keep the
    library's codec, and a [codec] table is taken as written."""
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.recipes.user import USER_IMAGE_CODEC

    r = get_recipe(str(user_recipe(tmp_path / "a")))
    assert r.codec_kwargs == {**USER_IMAGE_CODEC, "out_activation": "sigmoid"} and USER_IMAGE_CODEC["norm"] is True
    standardised = get_recipe(str(user_recipe(tmp_path / "s", extra='normalize = "standardize"')))
    assert standardised.codec_kwargs == USER_IMAGE_CODEC  # values outside [0, 1]: no sigmoid
    assert get_recipe(str(user_recipe(tmp_path / "b", extra="[codec]\nhidden = 64"))).codec_kwargs == {"hidden": 64}
    windows = (tmp_path / "a" / "mynet.toml").read_text().replace("[1, 8, 8]", "[3, 1, 64]")
    windows = windows.replace('format = "image-folder"', 'format = "npz"').replace('"mynet"', '"w"\nnum_classes = 3')
    (tmp_path / "a" / "w.toml").write_text(windows)
    assert get_recipe(str(tmp_path / "a" / "w.toml")).codec_kwargs == {}


def test_a_recipe_file_without_lam_weighs_reconstruction_per_input_value(tmp_path):
    """Without [sweep] lam the reconstruction term (a sum over the input's values) is weighed 1 / n: a larger
    input does not make it a larger share of the objective; a given lam is taken as written."""
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.recipes.user import size_scaled_lam

    assert [size_scaled_lam(s) for s in ((1, 28, 28), (1, 32, 32), (4, 1, 64), (3, 224, 224))] == \
        [0.001, 0.001, 0.004, 7e-06]
    r = get_recipe(str(user_recipe(tmp_path / "a")))
    assert r.default_lam == 0.02  # 1 / 64 pixels, to one significant digit
    shown = json.loads(run("recipes", "show", str(tmp_path / "a" / "mynet.toml")).output)
    assert shown["default_lam"] == 0.02
    assert get_recipe(str(user_recipe(tmp_path / "b", extra="[sweep]\nlam = 0.01"))).default_lam == 0.01


def test_augment_auto_flips_a_small_image_split_only():
    """auto: the flipped views where a codec overfits (a few thousand images), none for a large split or
    for 1-D windows (height 1), and an explicit value as given."""
    from tasknet_edge.data.splits import AUTO_FLIPS_MAX_SAMPLES, ArraySplit

    def split(n: int, shape: tuple[int, ...]) -> ArraySplit:
        return ArraySplit(np.zeros((n, *shape), np.float32), np.zeros(n, np.int64))

    assert split(3000, (1, 32, 32)).resolve_augment("auto") == "flips"
    assert split(AUTO_FLIPS_MAX_SAMPLES + 1, (1, 4, 4)).resolve_augment("auto") == "none"
    assert split(3000, (4, 1, 64)).resolve_augment("auto") == "none"
    assert split(3000, (1, 32, 32)).resolve_augment("none") == "none"
    assert len(split(10, (1, 8, 8)).augmented(split(10, (1, 8, 8)).resolve_augment("auto"))) == 40
