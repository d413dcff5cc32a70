"""The PCA feature probe: an exact reference on a small cut (MNIST task net, data slices)."""

from __future__ import annotations

import numpy as np
import pytest
from tasknet_edge.benchmarks.feature_probe import main, probe

from tasknet_edge.errors import UserError


def test_probe_is_monotone_and_exact_at_full_rank(mnist_home):
    res = probe("mnist", "stage2", [1, 8, 64], fit_samples=400, limit=400, test_limit=300, home=mnist_home,
                log=lambda *_: None)
    assert res["feature_shape"] == [32, 7, 7] and res["fit_samples"] == 400 and res["test_samples"] == 300
    rows = res["rows"]
    kept = [r["variance_kept"] for r in rows]
    mse = [r["mse_per_value"] for r in rows]
    assert kept == sorted(kept) and mse == sorted(mse, reverse=True) and 0 < kept[0] < kept[-1] <= 1.0
    assert rows[-1]["agreement_with_f"] > rows[0]["agreement_with_f"]
    # as many components as fit samples: all of the training variance
    full = probe("mnist", "stage2", [400], fit_samples=400, limit=400, test_limit=300, home=mnist_home,
                 log=lambda *_: None)
    assert full["rows"][0]["variance_kept"] == pytest.approx(1.0)
    from tasknet_edge.models.store import load_task_model, predict_logits
    from tasknet_edge.recipes import get_recipe

    recipe = get_recipe("mnist")
    f, _ = load_task_model(recipe, recipe.load_data(), mnist_home)
    test = get_recipe("mnist").load_data().test.head(300)
    assert res["f_test_accuracy"] == pytest.approx(float(np.mean(predict_logits(f, test.x).argmax(1).numpy()
                                                                 == test.y)))
    assert np.isfinite(res["feature_variance_per_value"])


def test_probe_bad_input(mnist_home, capsys):
    with pytest.raises(UserError, match="valid Z: 1..400"):
        probe("mnist", "stage2", [401], fit_samples=400, limit=400, test_limit=100, home=mnist_home,
              log=lambda *_: None)
    assert main(["--recipe", "mnist", "--cut", "nope"]) == 2
    assert "unknown cut 'nope'" in capsys.readouterr().err
