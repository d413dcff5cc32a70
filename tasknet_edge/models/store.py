"""Task models: the frozen networks a codec is trained around, how they are pre-trained once, and where
they are stored.

No pre-trained weights can be downloaded here, so ``tasknet pretrain RECIPE`` trains the task network
once and stores it under ``$TASKNET_HOME/models/<recipe>/<key>/`` with its hash, where the key names the
architecture, the given weights and the data (a model is only ever used with the data it was made for);
every later command finds it there and checks the hash before using it.  A network that is trained
already is measured and recorded instead (:func:`adopt`).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tasknet_edge.data.layouts import split_notes
from tasknet_edge.errors import UserError, one_line, reading
from tasknet_edge.models.fitting import fit
from tasknet_edge.models.inference import predict_logits
from tasknet_edge.models.probe import check_output_width
from tasknet_edge.models.regression import describe_metric
from tasknet_edge.store.artifacts import (
    check_output_dir,
    load_checkpoint,
    manifest,
    require_free_space,
    save_checkpoint,
    sha256_file,
    state_dict_sha256,
    write_json,
)
from tasknet_edge.store.records import read_task_model_record
from tasknet_edge.train.hardware import channels_last


def tasknet_home() -> Path:
    """Where task models and caches live: ``$TASKNET_HOME``, else ``~/.cache/tasknet-edge``."""
    return Path(os.environ.get("TASKNET_HOME") or Path.home() / ".cache" / "tasknet-edge")


class ResBlock(nn.Module):
    """A basic residual block (two 3x3 convs), as in the paper's ResNet task net, with a 1x1 projection."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU()
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + self.shortcut(x))


def residual_cnn(in_channels: int = 1, num_classes: int = 10, widths: tuple[int, ...] = (16, 32, 64)) -> nn.Sequential:
    """A small ResNet as an ``nn.Sequential`` of named stages, so it can be cut at any stage by name."""
    layers: dict[str, nn.Module] = {
        "stem": nn.Sequential(nn.Conv2d(in_channels, widths[0], 3, 1, 1, bias=False), nn.BatchNorm2d(widths[0]),
                              nn.ReLU()),
    }
    for i in range(1, len(widths)):
        layers[f"stage{i}"] = ResBlock(widths[i - 1], widths[i], stride=2)
    layers["head"] = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(widths[-1], num_classes))
    return nn.Sequential(OrderedDict(layers))


# (convolution, batch norm right after it) attribute pairs of the task nets shipped here: efficientnet_pytorch's
# MBConvBlock, stem and head (also on EfficientNetPrefix/Suffix), and ResBlock.
_CONV_BN_PAIRS = (("_expand_conv", "_bn0"), ("_depthwise_conv", "_bn1"), ("_project_conv", "_bn2"),
                  ("_conv_stem", "_bn0"), ("_conv_head", "_bn1"), ("conv1", "bn1"), ("conv2", "bn2"))


def fold_norms(seq: nn.Sequential) -> int:
    """Fold each eval-mode batch norm into the conv/linear layer right before it in ``seq``, in place
    (the norm becomes Identity).  Returns how many were folded."""
    names = [n for n, _ in seq.named_children()]
    return sum(_fold_pair(seq, a, b) for a, b in zip(names, names[1:], strict=False))


def _fold_pair(mod: nn.Module, layer_name: str, bn_name: str) -> bool:
    from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

    layer, bn = getattr(mod, layer_name), getattr(mod, bn_name)
    if not (isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d)) and bn.track_running_stats):
        return False
    if isinstance(layer, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and layer.out_channels == bn.num_features:
        fused = fuse_conv_bn_eval(layer, bn)
    elif isinstance(layer, nn.Linear) and isinstance(bn, nn.BatchNorm1d) and layer.out_features == bn.num_features:
        fused = fuse_linear_bn_eval(layer, bn)
    else:
        return False
    fused.requires_grad_(layer.weight.requires_grad)
    setattr(mod, layer_name, fused)
    setattr(mod, bn_name, nn.Identity())
    return True


def folded_copy(model: nn.Module, example: torch.Tensor, atol: float = 1e-4) -> tuple[nn.Module, int]:
    """A frozen copy of ``model`` with each eval-mode batch norm folded into the convolution before it.

    Frozen, a batch norm is an affine map per channel, but it still costs a pass forward and one backward
    in every training step of a codec; folded, those passes are gone (EfficientNet-B0 has 49 of them).
    Pairs come from ``nn.Sequential`` neighbours and the known attribute names above; the copy is checked
    against the unfolded (eval-mode) model on ``example`` and, if it disagrees, the unfolded copy is
    returned.  ``model`` itself is not touched.  Returns (copy, number of folded norms).
    """
    import copy

    plain = freeze(copy.deepcopy(model))
    out = copy.deepcopy(plain)
    folded = 0
    for mod in list(out.modules()):
        if isinstance(mod, nn.Sequential):
            folded += fold_norms(mod)
        folded += sum(_fold_pair(mod, a, b) for a, b in _CONV_BN_PAIRS if hasattr(mod, a) and hasattr(mod, b))
    with torch.no_grad():
        same = torch.allclose(out(example), plain(example), atol=atol, rtol=1e-3)
    return (out, folded) if same else (plain, 0)


def freeze(model: nn.Module) -> nn.Module:
    """Clamp a task model (Algorithm 1, line 3): eval mode, no gradients for its parameters."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _shift_augment(x: torch.Tensor, max_shift: int, gen: torch.Generator) -> torch.Tensor:
    """Random translations by up to ``max_shift`` pixels (zero fill): the cheap augmentation digits need."""
    if max_shift <= 0:
        return x
    n, _, h, w = x.shape
    pad = nn.functional.pad(x, (max_shift,) * 4)
    dx, dy = (torch.randint(0, 2 * max_shift + 1, (2,), generator=gen)).tolist()
    return pad[:, :, dy : dy + h, dx : dx + w]


def flip_rot_augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Flips and 90-degree rotations: physically valid for orbital terrain images."""
    k = int(torch.randint(0, 4, (1,), generator=gen))
    x = torch.rot90(x, k, dims=(2, 3))
    if int(torch.randint(0, 2, (1,), generator=gen)):
        x = torch.flip(x, dims=(3,))
    return x


def accuracy(logits: torch.Tensor, y: np.ndarray | torch.Tensor) -> float:
    """Share of correct predictions, counted exactly (a float32 mean puts 1440/1600 just below 0.90)."""
    return int((logits.argmax(1) == torch.as_tensor(y)).sum()) / len(logits) if len(logits) else float("nan")


def fit_classifier(model: nn.Module, data, *, epochs: int, lr: float = 3e-3, batch_size: int = 128,
                   weight_decay: float = 1e-4, label_smoothing: float = 0.0, augment: str = "shift",
                   max_shift: int = 2, seed: int = 0, progress: bool = True, log=print) -> dict[str, Any]:
    """Supervised pre-training of a task network (:func:`~tasknet_edge.models.fitting.fit`); returns its
    history, with the validation accuracy after each epoch (the split that selects; test is only reported)."""
    x = torch.as_tensor(data.train.x)
    y = torch.as_tensor(data.train.y)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=label_smoothing)

    def batch_loss(idx: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        xb = x[idx]
        xb = _shift_augment(xb, max_shift, gen) if augment == "shift" else flip_rot_augment(xb, gen) \
            if augment == "fliprot" else xb
        return loss_fn(model(channels_last(xb)), y[idx])  # NHWC: the fast CPU conv kernels

    def validate(mean_loss: float) -> tuple[dict[str, float], str]:
        va = accuracy(predict_logits(model, data.valid.x), data.valid.y)
        return {"valid_accuracy": va}, f"train loss {mean_loss:.4f}, valid accuracy {va:.4f}"

    return fit(model, len(x), batch_loss, validate, epochs=epochs, lr=lr, batch_size=batch_size,
               weight_decay=weight_decay, seed=seed, progress=progress, log=log)


def _check_can_store(out: Path, model: nn.Module) -> None:
    """Before minutes of training: the task model must be storable (a read-only or full TASKNET_HOME is an
    error now, not after the training)."""
    check_output_dir(out)
    weight_bytes = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    # the new file beside the one it replaces, and its record
    require_free_space(out, 2 * weight_bytes + (64 << 10), f"task model store {str(out)!r}")


def model_identity(recipe, data_sha256: str) -> dict[str, Any]:
    """What a stored task model is made of: the recipe, its architecture, its given weights (if any) and
    the data.  A model made for other data or other weights is another model."""
    return {"recipe": recipe.name, "architecture": recipe.architecture_id(),
            "weights_sha256": recipe.weights_sha256(), "data_sha256": data_sha256}


def model_dir(recipe, data_sha256: str, home: Path | None = None) -> Path:
    """``$TASKNET_HOME/models/<recipe>/<key>``: one directory per (recipe, architecture, weights, data)."""
    ident = json.dumps(model_identity(recipe, data_sha256), sort_keys=True).encode()
    return (home or tasknet_home()) / "models" / recipe.name / hashlib.sha256(ident).hexdigest()[:16]


def _records_of(recipe, home: Path | None) -> list[dict[str, Any]]:
    """The task model records stored for ``recipe`` (any data), readable ones only."""
    out = []
    for p in sorted(((home or tasknet_home()) / "models" / recipe.name).glob("*/task_model.json")):
        try:
            out.append(read_task_model_record(p))
        except UserError:
            continue
    return out


def _gate(recipe, valid_acc: float, min_accuracy: float | None, what: str) -> None:
    """The accuracy gate exists only when asked for, and reads the validation split (test is reported)."""
    if min_accuracy is not None and valid_acc < min_accuracy:
        raise UserError(f"{what} reached {valid_acc:.4f} validation accuracy, below --min-accuracy "
                        f"{min_accuracy:g}")


def _expected_note(recipe, data, valid_acc: float, log) -> None:
    expected = getattr(recipe, "expected_accuracy", None)
    if expected and not data.info.get("user_data") and valid_acc < expected:
        log(f"note: {valid_acc:.4f} validation accuracy is below the {expected:g} this recipe reaches on its "
            f"default data (more --epochs may help)")


def _record(recipe, data, out: Path, model: nn.Module, valid_acc: float | None, test_acc: float | None,
            extra: dict[str, Any], config: dict[str, Any], inputs: dict[str, str]) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    weights = out / "task_model.pt"
    file_sha256 = save_checkpoint(weights, {"state_dict": model.state_dict()})
    info = {
        "recipe": recipe.name,
        "recipe_ref": recipe.ref,
        "test_accuracy": test_acc,
        "valid_accuracy": valid_acc,
        "weights": weights.name,
        "file_sha256": file_sha256,
        "state_sha256": state_dict_sha256(model),
        "data_sha256": data.sha256,
        "data_name": data.name,
        "data_source": data.source,
        "data_splits": data.info.get("splits"),
        "identity": model_identity(recipe, data.sha256),
        **extra,
        "manifest": manifest({"recipe": recipe.ref, **config}, {"data": data.sha256, **inputs}),
    }
    write_json(out / "task_model.json", info)
    return info


def _stored(recipe, data, out: Path, log) -> dict[str, Any] | None:
    """The record of the task model stored in ``out`` (saying so), or None when there is none."""
    info_path = out / "task_model.json"
    if not info_path.exists():
        return None
    info = read_task_model_record(info_path)
    log(f"task model for {recipe.display_name!r} on {data.name!r} already stored: {describe_metric(info, 'valid')}, "
        f"{describe_metric(info, 'test')} ({out})")
    return info


def pretrain(recipe, *, data_dir: str | None = None, home: Path | None = None, epochs: int | None = None,
             limit: int | None = None, seed: int = 0, progress: bool = True, force: bool = False,
             min_accuracy: float | None = None, log=print) -> dict[str, Any]:
    """Train the recipe's task network once for this data and store it with its hashes.  Reuses a stored
    one (made for the same data) unless ``force``.  A recipe whose network is already trained (given
    weights) is not trained: its accuracy is measured and recorded (:func:`adopt`).

    ``limit`` trains on a slice (for tests).  ``min_accuracy`` gates on the validation split.
    """
    data = recipe.load_data(data_dir)
    for line in split_notes(data.info):
        log(line)
    out = model_dir(recipe, data.sha256, home)
    if not force and (info := _stored(recipe, data, out, log)) is not None:
        return info
    if recipe.weights_file is not None:
        log(f"{recipe.display_name!r} is trained already ({recipe.weights_file}): measuring it on {data.name!r}, "
            f"no pre-training")
        return adopt(recipe, recipe.weights_file, data=data, home=home, min_accuracy=min_accuracy, log=log)
    if limit:
        data = replace(data, train=data.train.head(limit))
    kwargs = dict(recipe.pretrain_kwargs)
    if epochs is not None:
        kwargs["epochs"] = epochs
    torch.manual_seed(seed)  # the initial weights too, not only the training order, come from the seed
    model = recipe.build_task_model()
    _check_can_store(out, model)
    if recipe.task == "classification":
        check_output_width(model, recipe, recipe.display_name)
    init = recipe.init_pretraining(model)
    t0 = time.time()
    regression = recipe.task == "regression"
    if regression:
        from tasknet_edge.models.regression import fit_regressor, mse

        if min_accuracy is not None:
            raise UserError(f"{recipe.display_name!r} is a regression: it has no accuracy to gate on")
        hist = fit_regressor(model, data, seed=seed, progress=progress, log=log, **kwargs)
    else:
        hist = fit_classifier(model, data, seed=seed, progress=progress, log=log, **kwargs)
    seconds = time.time() - t0
    model.eval()
    losses: dict[str, Any] = {}
    if regression:  # the task loss is the metric; there is no accuracy
        valid_acc = test_acc = None
        losses = {"valid_task_loss": mse(model, data.valid.x, data.valid.y),
                  "test_task_loss": mse(model, data.test.x, data.test.y)}
    else:
        valid_acc = accuracy(predict_logits(model, data.valid.x), data.valid.y)
        test_acc = accuracy(predict_logits(model, data.test.x), data.test.y)  # reported, never a gate
        _gate(recipe, valid_acc, min_accuracy, "pretraining")
        _expected_note(recipe, data, valid_acc, log)
    info = _record(recipe, data, out, model, valid_acc, test_acc,
                   {"train_seconds": seconds, "limit": limit, "history": hist["history"], "init": init,
                    "task": recipe.task, **losses},
                   {"seed": seed, "data_dir": data_dir, "limit": limit, **kwargs},
                   {"init_weights": init["init"]["sha256"]} if isinstance(init.get("init"), dict) else {})
    log(f"task model for {recipe.display_name!r} on {data.name!r}: {describe_metric(info, 'valid')}, "
        f"{describe_metric(info, 'test')} in {seconds:.0f} s -> {out / 'task_model.pt'}")
    return info


def shipped_task_model(recipe, *, home: Path | None = None, log=print) -> dict[str, Any]:
    """The recipe's task model on its default data from the weights shipped with it (made by ``tasknet
    pretrain``, see ``Recipe.shipped_weights``): reused when stored already, else checked against its record
    (file hash, data hash) and adopted -- measured on this data, not trained."""
    weights = recipe.shipped_weights
    if weights is None or not Path(weights).is_file():
        raise UserError(f"{recipe.display_name!r} ships no task model weights; run 'tasknet pretrain {recipe.ref}'")
    data = recipe.load_data(None)
    if (info := _stored(recipe, data, model_dir(recipe, data.sha256, home), log)) is not None:
        return info
    record_path = Path(weights).with_suffix(".json")
    with reading(record_path, "shipped task model record"):
        record = json.loads(record_path.read_text())
    reinstall = f"reinstall tasknet-edge, or run 'tasknet pretrain {recipe.ref}'"
    if not isinstance(record, dict) or sha256_file(weights) != record.get("file_sha256"):
        raise UserError(f"shipped weights {str(weights)!r} do not match their record {str(record_path)!r}; {reinstall}")
    if record.get("data_sha256") != data.sha256:
        raise UserError(f"shipped weights {str(weights)!r} were made for data {str(record.get('data_sha256'))[:12]}, "
                        f"not the default data {data.sha256[:12]}; {reinstall}")
    log(f"task model for {recipe.display_name!r}: the shipped weights made by '{record.get('command')}' "
        f"(valid {record.get('valid_accuracy')}, test {record.get('test_accuracy')} when made); measuring them")
    return adopt(recipe, weights, data=data, home=home, log=log,
                 provenance={k: record.get(k) for k in ("command", "seed", "train_seconds", "valid_accuracy",
                                                         "test_accuracy", "state_sha256", "made")})


def adopt(recipe, weights: str | Path, *, data_dir: str | None = None, data=None, home: Path | None = None,
          min_accuracy: float | None = None, log=print, provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    """Store a task network trained elsewhere (a user's own weights, or a longer run) as the recipe's
    frozen task model for this data, after loading it as data and measuring its accuracy (recorded; gated
    only by ``min_accuracy``, on the validation split)."""
    model = recipe.build_task_model()
    if recipe.program_file is not None and Path(weights).resolve() == recipe.program_file:
        state: dict[str, Any] = {}  # a saved program carries its weights
    else:
        state = load_checkpoint(weights, "task model weights")
        sd = state.get("state_dict", state.get("model", state))
        try:
            model.load_state_dict(sd)
        except (RuntimeError, TypeError, AttributeError, KeyError) as e:
            raise UserError(f"weights {str(weights)!r} do not fit the {recipe.display_name!r} task architecture: "
                            f"{one_line(str(e).splitlines()[0] if str(e) else type(e).__name__, 200)}") from None
    model.eval()
    data = data if data is not None else recipe.load_data(data_dir)
    out = model_dir(recipe, data.sha256, home)
    _check_can_store(out, model)
    x = data.valid.x[:1]
    try:
        predict_logits(model, x)
    except RuntimeError as e:
        raise UserError(f"the task network of {recipe.display_name!r} does not take this data (one input "
                        f"{tuple(x.shape[1:])}): {one_line(str(e), 200)}") from None
    losses: dict[str, Any] = {}
    if recipe.task == "regression":  # measured by its task loss; there is no accuracy
        from tasknet_edge.models.regression import mse

        if min_accuracy is not None:
            raise UserError(f"{recipe.display_name!r} is a regression: it has no accuracy to gate on")
        test_acc = valid_acc = None
        losses = {"valid_task_loss": mse(model, data.valid.x, data.valid.y),
                  "test_task_loss": mse(model, data.test.x, data.test.y)}
    else:
        check_output_width(model, recipe, f"weights {str(weights)!r}")
        test_acc = accuracy(predict_logits(model, data.test.x, batch_size=256), data.test.y)
        valid_acc = accuracy(predict_logits(model, data.valid.x, batch_size=256), data.valid.y)
        _gate(recipe, valid_acc, min_accuracy, f"weights {str(weights)!r}")
    info = _record(recipe, data, out, model, valid_acc, test_acc,
                   {"train_seconds": None, "limit": None, "task": recipe.task, **losses,
                    "adopted_from": {"path": str(Path(weights).resolve()), "sha256": sha256_file(weights),
                                     "epoch": state.get("epoch"), "train_seconds": state.get("train_seconds"),
                                     "history": state.get("history"), "provenance": provenance}},
                   {"data_dir": data_dir, "adopted": str(weights)}, {"weights": sha256_file(weights)})
    log(f"task model for {recipe.display_name!r} on {data.name!r} from {weights}: {describe_metric(info, 'valid')}, "
        f"{describe_metric(info, 'test')} (measured, not trained) -> {out / 'task_model.pt'}")
    if (note := seen_valid_note(data.info, valid_acc, test_acc)) is not None:
        log(note)
    return info


SEEN_VALID_GAP = 0.03  # f reading its carved validation images this much better than its test images


def seen_valid_note(info: dict[str, Any], valid_acc: float | None, test_acc: float | None) -> str | None:
    """A note when the validation split was carved from train and given weights read it clearly better than
    the test split: the network was most likely trained on those images, so validation scores (restarts,
    early stopping) read high; test figures are unaffected."""
    if "valid" not in (info.get("splits_made") or {}) or valid_acc is None or test_acc is None:
        return None
    if valid_acc - test_acc < SEEN_VALID_GAP:
        return None
    return (f"note: the network reads the validation split (carved from train) at {100 * valid_acc:.1f}% but the "
            f"test split at {100 * test_acc:.1f}%: it was likely trained on those images, so validation "
            f"figures read high (a valid/ folder of images it never saw avoids this)")


@dataclass
class DataRef:
    """The identity of a data set without its arrays."""

    sha256: str
    name: str
    info: dict[str, Any]


def load_task_model(recipe, data, home: Path | None = None, log=print) -> tuple[nn.Module, dict[str, Any]]:
    """The stored, frozen task network of a recipe for ``data`` (a Splits), after checking its file hash.

    A network that is trained already (the recipe gives weights) is measured and stored on first use.  One
    stored for other data is refused, naming both data hashes.  ``data`` may be a data hash alone (a run
    loaded without its data), when the model is stored already."""
    if isinstance(data, str):
        data = DataRef(data, data[:12], {})
    out = model_dir(recipe, data.sha256, home)
    info_path = out / "task_model.json"
    fix = f"'tasknet pretrain {recipe.ref}" + (" --data-dir DIR'" if data.info.get("user_data") else "'")
    if not info_path.exists():
        if recipe.weights_file is not None and not isinstance(data, DataRef):
            adopt(recipe, recipe.weights_file, data=data, home=home, log=log)
        else:
            others = [r for r in _records_of(recipe, home) if r.get("data_sha256") != data.sha256]
            if others:
                o = others[0]
                raise UserError(f"the stored task model of {recipe.display_name!r} was made for data "
                                f"{str(o.get('data_sha256'))[:12]} ({o.get('data_name')}), not this data "
                                f"{data.sha256[:12]} ({data.name}); run {fix} for this data")
            raise UserError(f"no task model for {recipe.display_name!r} on data {data.name!r} ({data.sha256[:12]}) "
                            f"in {out.parent}; run {fix} first")
    info = read_task_model_record(info_path)
    if info.get("data_sha256") not in (None, data.sha256):
        raise UserError(f"{str(info_path)!r} was made for data {str(info['data_sha256'])[:12]}, not this data "
                        f"{data.sha256[:12]}")
    name = info.get("weights") or "task_model.pt"
    if Path(name).name != name:
        raise UserError(f"{str(info_path)!r}: field 'weights' must be a file name beside it, got {name!r}")
    weights = out / name
    redo = f"run 'tasknet pretrain {recipe.ref} --force'"
    if not weights.is_file():
        raise UserError(f"task model checkpoint {weights} is missing; {redo}")
    state = load_checkpoint(weights, "task model checkpoint", sha256=info["file_sha256"], fix=redo)
    model = recipe.build_task_model()
    try:
        model.load_state_dict(state["state_dict"])
    except (KeyError, RuntimeError) as e:
        raise UserError(f"task model checkpoint {weights} does not fit the {recipe.display_name!r} architecture: "
                        f"{str(e).splitlines()[0][:200]}") from None
    return freeze(model), info
