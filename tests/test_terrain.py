"""The synthetic terrain generator, the HiRISE v3 loader and the terrain recipe (all CPU, small, fixed seeds)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasknet_edge.data import terrain
from tasknet_edge.data.hirise import area_resize, landmark_key, load_hirise
from tasknet_edge.data.terrain import SPLIT_SIZES, synthetic_arrays, to_input
from tasknet_edge.errors import UserError
from tasknet_edge.recipes.terrain import EFFNET_B0_BLOCKS, RECIPE

# ----------------------------------------------------------------------------- generator


def test_deterministic_and_per_image_seeded():
    a, la = terrain.generate(16, seed=123)
    b, lb = terrain.generate(16, seed=123)
    assert a.tobytes() == b.tobytes() and np.array_equal(la, lb)
    # image k depends only on its own seed, not on its position in a batch
    c, lc = terrain.generate(3, seed=128)
    assert np.array_equal(c, a[5:8]) and np.array_equal(lc, la[5:8])
    d, _ = terrain.generate(16, seed=124)
    assert d[0].tobytes() != a[0].tobytes()


def test_shapes_dtypes_ranges_and_balance():
    x, y = terrain.generate(32, seed=0)
    assert x.shape == (32, 64, 64) and x.dtype == np.uint8
    assert y.shape == (32,) and y.dtype == np.int64
    assert np.array_equal(np.bincount(y, minlength=8), np.full(8, 4))
    assert x.reshape(32, -1).std(axis=1).min() > 10  # not blank: the stretch keeps contrast
    assert 40 < x.mean() < 200
    small, _ = terrain.generate(8, seed=0, size=32)
    assert small.shape == (8, 32, 32)
    assert len(terrain.CLASSES) == 8 and terrain.CLASSES[0] == "other" and terrain.CLASSES[7] == "spider"


def test_split_seed_ranges_are_disjoint():
    ranges = sorted((terrain.SPLIT_SEEDS[s], terrain.SPLIT_SEEDS[s] + n) for s, n in SPLIT_SIZES.items())
    assert all(hi <= lo2 for (_, hi), (lo2, _) in zip(ranges, ranges[1:], strict=False))
    assert all(n % 8 == 0 for n in SPLIT_SIZES.values())  # exactly balanced splits


def _features(imgs: np.ndarray) -> np.ndarray:
    """Cheap rotation-invariant statistics: radial power spectrum, histogram, gradients, radial profile."""
    x = imgs.astype(np.float64) / 255.0
    n, s, _ = x.shape
    x = x - x.mean(axis=(1, 2), keepdims=True)
    power = np.abs(np.fft.fft2(x)) ** 2
    f = np.sqrt(np.fft.fftfreq(s)[:, None] ** 2 + np.fft.fftfreq(s)[None, :] ** 2)
    fb = np.minimum((f / 0.5 * 12).astype(int), 11)
    ps = np.stack([np.log(power[:, fb == k].mean(1) + 1e-9) for k in range(12)], 1)
    flat = x.reshape(n, -1)
    q = np.percentile(flat, [1, 5, 25, 50, 75, 95, 99], axis=1).T
    gy, gx = np.gradient(x, axis=(1, 2))
    gq = np.percentile(np.sqrt(gx ** 2 + gy ** 2).reshape(n, -1), [50, 90, 99], axis=1).T
    c = np.arange(s) + 0.5 - s / 2
    rb = np.minimum((np.sqrt(c[:, None] ** 2 + c[None, :] ** 2) / (s / 2) * 6).astype(int), 6)
    rad = np.stack([x[:, rb == k].mean(1) for k in range(7)] + [x[:, rb == k].std(1) for k in range(7)], 1)
    skew = ((flat / flat.std(1, keepdims=True)) ** 3).mean(1, keepdims=True)
    return np.concatenate([ps, q, gq, rad, skew], 1)


def test_classes_are_distinguishable_by_cheap_statistics():
    """A tiny MLP on hand-made statistics beats chance for every class (the CNN should do far better)."""
    xtr, ytr = terrain.generate(256, seed=5_000_000)
    xte, yte = terrain.generate(128, seed=6_000_000)
    ftr, fte = _features(xtr), _features(xte)
    mu, sd = ftr.mean(0), ftr.std(0) + 1e-9
    a = torch.tensor((ftr - mu) / sd, dtype=torch.float32)
    b = torch.tensor((fte - mu) / sd, dtype=torch.float32)
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(a.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 8))
    opt = torch.optim.Adam(mlp.parameters(), 1e-2, weight_decay=1e-3)
    target = torch.as_tensor(ytr)
    for _ in range(300):
        loss = torch.nn.functional.cross_entropy(mlp(a), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = mlp(b).argmax(1).numpy()
    recall = [float((pred[yte == c] == c).mean()) for c in range(8)]
    assert (pred == yte).mean() > 0.45, recall
    assert min(recall) >= 0.25, dict(zip(terrain.CLASSES, recall, strict=True))  # chance is 0.125


def test_contact_sheet(tmp_path):
    out = terrain.contact_sheet(tmp_path / "sheet.png", per_class=1, size=32)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_config_hash_tracks_version_and_size():
    assert terrain.config_hash(64) == terrain.config_hash(64)
    assert terrain.config_hash(64) != terrain.config_hash(32)


# ----------------------------------------------------------------------------- recipe


def test_synthetic_cache_roundtrip(tmp_path):
    sizes = {"train": 16, "valid": 8, "test": 8}
    first = synthetic_arrays(32, sizes, cache=tmp_path)
    files = list(tmp_path.glob("terrain-*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob(".*.tmp"))
    second = synthetic_arrays(32, sizes, cache=tmp_path)
    for s in sizes:
        assert np.array_equal(first[s][0], second[s][0]) and np.array_equal(first[s][1], second[s][1])
    files[0].write_bytes(b"garbage")  # a damaged cache is regenerated, not an error
    third = synthetic_arrays(32, sizes, cache=tmp_path)
    assert np.array_equal(first["train"][0], third["train"][0])
    x = to_input(first["train"][0])
    assert x.shape == (16, 3, 32, 32) and x.dtype == np.float32 and 0.0 <= x.min() and x.max() <= 1.0
    assert np.array_equal(x[:, 0], x[:, 2])


def test_recipe_attributes_and_registry():
    from tasknet_edge.recipes import RECIPES, get_recipe

    assert get_recipe("terrain") is RECIPE and "SYNTHETIC" in RECIPES["terrain"].summary
    assert RECIPE.num_classes == 8 and RECIPE.input_shape == (3, 64, 64) and RECIPE.task == "classification"
    assert RECIPE.expected_accuracy == 0.90
    assert {"epochs", "lr", "batch_size"} <= set(RECIPE.pretrain_kwargs)
    from tasknet_edge.codec.codec import Codec

    codec = Codec(RECIPE.input_shape, 16, **RECIPE.codec_kwargs)
    x_hat, _, _ = codec(torch.rand(2, *RECIPE.input_shape))
    assert x_hat.shape == (2, *RECIPE.input_shape)


def test_task_model_forward_and_cuts():
    torch.manual_seed(0)
    model = RECIPE.build_task_model(64).eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 64))
    assert out.shape == (1, 8)
    cuts = RECIPE.cuts(model)
    assert cuts == list(EFFNET_B0_BLOCKS) and len(cuts) == 16 and len(model._blocks) == 16
    assert cuts[10] == "5c"
    from tasknet_edge.split.cut import efficientnet_block_names

    assert efficientnet_block_names(model) == cuts  # the split engine names the same blocks


# ----------------------------------------------------------------------------- HiRISE loader


def _png(path, value: int, size: int = 20) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    a = np.full((size, size), value, np.uint8)
    a[: size // 2] = 255 - value
    Image.fromarray(a).save(path)


def test_hirise_labels_file_layout(tmp_path):
    img = tmp_path / "map-proj-v3"
    lines = []
    for k in range(10):
        for aug in ("", "-r90", "-fh"):
            name = f"ESP_0000{k:02d}_1234_RED-0001{aug}.jpg"
            _png(img / name, 10 * k)  # PNG bytes under a .jpg name: Pillow reads by content
            lines.append(f"{name} {k % 8}")
    (tmp_path / "labels-map-proj-v3.txt").write_text("\n".join(lines) + "\n")
    data = load_hirise(tmp_path, size=16, cache=tmp_path / "cache")
    assert len(data.train) + len(data.valid) + len(data.test) == 30
    assert data.train.x.shape[1:] == (3, 16, 16) and data.train.x.dtype == np.float32
    assert len(data.valid) == 3 and len(data.test) == 3  # one landmark (three copies) each
    assert data.info["synthetic"] is False and "80/10/10" in data.info["split"]
    # copies of one landmark never straddle splits
    assert landmark_key("ESP_000001_1234_RED-0001-r90.jpg") == landmark_key("ESP_000001_1234_RED-0001.jpg")
    again = load_hirise(tmp_path, size=16, cache=tmp_path / "cache")  # from the cache
    assert np.array_equal(again.test.x, data.test.x) and again.sha256 == data.sha256


def test_hirise_three_column_split(tmp_path):
    img = tmp_path / "map-proj-v3_2"
    lines = []
    for k, split in enumerate(["train"] * 4 + ["val", "test"]):
        _png(img / f"a{k}.jpg", 30 * k)
        lines.append(f"a{k}.jpg {k} {split}")
    (tmp_path / "labels-map-proj-v3_2_train_val_test.txt").write_text("\n".join(lines))
    data = load_hirise(tmp_path, size=8, cache=tmp_path / "cache")
    assert (len(data.train), len(data.valid), len(data.test)) == (4, 1, 1)
    assert data.test.y.tolist() == [5] and data.info["split"] == "given"


def test_hirise_class_folder_layout(tmp_path):
    for c, name in enumerate(("other", "crater", "dark_dune", "7")):
        for k in range(4):
            _png(tmp_path / name / f"img{c}_{k}.png", 20 * c + k)
    (tmp_path / "notes").mkdir()  # an unrelated folder is ignored
    data = load_hirise(tmp_path, size=12, cache=tmp_path / "cache")
    labels = np.concatenate([data.train.y, data.valid.y, data.test.y])
    assert sorted(set(labels.tolist())) == [0, 1, 2, 7] and len(labels) == 16
    assert data.train.x.shape[1:] == (3, 12, 12)


def test_hirise_bad_dirs_raise_user_error(tmp_path):
    with pytest.raises(UserError, match="not a directory"):
        load_hirise(tmp_path / "missing")
    with pytest.raises(UserError, match="class folders"):
        load_hirise(tmp_path)  # empty
    (tmp_path / "labels-map-proj-v3.txt").write_text("only_one_column\n")
    with pytest.raises(UserError, match="line 1"):
        load_hirise(tmp_path)
    (tmp_path / "labels-map-proj-v3.txt").write_text("x.jpg 9\n")
    with pytest.raises(UserError, match="label 0-7"):
        load_hirise(tmp_path)
    (tmp_path / "labels-map-proj-v3.txt").write_text("x.jpg 1\n")
    with pytest.raises(UserError, match="missing"):
        load_hirise(tmp_path)
    (tmp_path / "map-proj-v3").mkdir()
    (tmp_path / "map-proj-v3" / "x.jpg").write_bytes(b"not an image")
    _png(tmp_path / "map-proj-v3" / "y.jpg", 0)
    _png(tmp_path / "map-proj-v3" / "z.jpg", 0)
    (tmp_path / "labels-map-proj-v3.txt").write_text("x.jpg 1\ny.jpg 2\nz.jpg 3\n")
    with pytest.raises(UserError, match="cannot read image"):
        load_hirise(tmp_path, cache=tmp_path / "cache")


def test_area_resize_preserves_mean():
    a = np.arange(30 * 20, dtype=np.float64).reshape(30, 20)
    r = area_resize(a, 8)
    assert r.shape == (8, 8) and abs(r.mean() - a.mean()) < 1e-9
