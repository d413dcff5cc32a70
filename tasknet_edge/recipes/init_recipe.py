"""``tasknet init``: a recipe file written from what the data and the network say about themselves.

The data folder gives its format, its split folders, its classes (class folders) and the input shape
(from an image); the network, built and given its weights, gives its output width in a dry forward pass
and its cut points.  The TOML written is commented and runs as it is (``tasknet pretrain FILE``); what
cannot be inferred is refused in one line, before anything is written.
"""

from __future__ import annotations

import inspect
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasknet_edge.errors import UserError, one_line


@dataclass
class DataFacts:
    format: str
    path: Path
    input_shape: list[int]
    num_classes: int
    classes: list[str] | None
    splits: dict[str, int] = field(default_factory=dict)  # split -> samples the files give (empty: flat)


def inspect_images(root: Path) -> DataFacts:
    """An image folder: class folders (under split folders or not), and one image's size and channels."""
    from PIL import Image, UnidentifiedImageError

    from tasknet_edge.data.layouts import find_split_dirs
    from tasknet_edge.data.user import IMAGE_SUFFIXES, check_class_names, folder_classes

    dirs = find_split_dirs(root)
    classes = folder_classes(root)
    where = f"data folder {str(root)!r}"
    if not classes:
        raise UserError(f"{where} has no class folders (<class>/*.png, or train/<class>/*.png); put each class's "
                        f"images in a folder named after it")
    check_class_names(classes, where)
    tops = dirs or {"all": root}
    splits = {s: sum(1 for c in classes if (t / c).is_dir() for p in (t / c).iterdir()
                     if p.suffix.lower() in IMAGE_SUFFIXES) for s, t in tops.items()}
    first = next((p for t in tops.values() for c in classes if (t / c).is_dir()
                  for p in sorted((t / c).iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES), None)
    if first is None:
        raise UserError(f"{where} holds no images ({', '.join(IMAGE_SUFFIXES)}) in its class folders")
    try:
        with Image.open(first) as im:
            w, h = im.size
            mode = im.mode
    except (UnidentifiedImageError, OSError) as e:
        raise UserError(one_line(f"image {str(first)!r} cannot be read: {e}")) from None
    channels = 1 if mode in ("1", "L", "I", "I;16", "F") else 3
    return DataFacts("image-folder", root, [channels, h, w], len(classes), classes, splits if dirs else {})


def inspect_npz(path: Path) -> DataFacts:
    """An .npz of x and y (or x_train, y_train, ...): the input shape from x, the classes from y."""
    import numpy as np

    from tasknet_edge.errors import reading

    with reading(path, "npz file"), np.load(path, allow_pickle=False) as f:
        keys = set(f.files)
        xk = "x" if "x" in keys else "x_train" if "x_train" in keys else None
        if xk is None:
            raise UserError(f"npz file {str(path)!r} has no array x or x_train (has: {', '.join(sorted(keys))})")
        shape = list(f[xk].shape[1:])
        ys = [f[k] for k in keys if k == "y" or k.startswith("y_")]
        splits = {k[2:]: len(f[k]) for k in keys if k.startswith("y_")}
    if len(shape) == 2:
        shape = [1, *shape]  # (N, H, W) grey images
    if not ys or not all(np.issubdtype(y.dtype, np.integer) and len(y) for y in ys):
        raise UserError(f"npz file {str(path)!r} has no integer labels y to count the classes from")
    return DataFacts("npz", path, [int(d) for d in shape], int(max(int(y.max()) for y in ys)) + 1, None, splits)


def inspect_data(data: Path) -> DataFacts:
    if data.is_dir():
        return inspect_images(data)
    if data.is_file() and data.suffix == ".npz":
        return inspect_npz(data)
    if data.suffix == ".csv" or (data.is_dir() and any(data.glob("*.csv"))):
        raise UserError("CSV logs cannot be described from the files alone: write [data] format = \"csv-windows\", "
                        "columns, label_column and classes by hand (see the README's recipe keys)")
    raise UserError(f"--data {str(data)!r} is neither a folder of class folders of images nor an .npz file")


@dataclass
class ModelFacts:
    build: str
    args: dict[str, Any]
    weights: Path | None
    width: int
    cuts: list[Any]  # CutPoint


def inspect_model(spec: str, weights: Path | None, base: Path, data: DataFacts) -> ModelFacts:
    """Build the network (with ``num_classes`` when its build takes it and no weights fix the width), load
    its weights as data, and run one input of the data's shape through it."""
    from tasknet_edge.models.probe import output_width
    from tasknet_edge.recipes.callables import load_callable
    from tasknet_edge.split.cut_points import auto_cut_points
    from tasknet_edge.store.artifacts import load_checkpoint

    fn = load_callable(spec, base, "build", "--model")
    params = inspect.signature(fn).parameters
    args: dict[str, Any] = {}
    if "num_classes" in params:
        args["num_classes"] = data.num_classes
    if "in_channels" in params:
        args["in_channels"] = data.input_shape[0]
    try:
        model = fn(**args)
    except Exception as e:  # the user's build function
        raise UserError(one_line(f"--model {spec!r} failed: {type(e).__name__}: {e}")) from None
    from torch import nn

    if not isinstance(model, nn.Module):
        raise UserError(f"--model {spec!r} returned {type(model).__name__}, not a torch nn.Module")
    if weights is not None:
        state = load_checkpoint(weights, "weights")
        try:
            model.load_state_dict(state.get("state_dict", state.get("model", state)))
        except (RuntimeError, TypeError, AttributeError, KeyError) as e:
            raise UserError(f"weights {str(weights)!r} do not fit --model {spec!r}: "
                            f"{one_line(str(e).splitlines()[0] if str(e) else type(e).__name__, 200)}") from None
    width = output_width(model, data.input_shape, f"--model {spec!r}")
    if width != data.num_classes:
        raise UserError(f"--model {spec!r} outputs {width} class scores but {str(data.path)!r} has "
                        f"{data.num_classes} classes; they must be equal")
    return ModelFacts(spec, args, weights, width, auto_cut_points(model, data.input_shape))


def _rel(path: Path, start: Path) -> str:
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def recipe_text(name: str, data: DataFacts, model: ModelFacts, out_dir: Path) -> str:
    """The commented TOML of a recipe for this data and network."""
    from tasknet_edge.recipes.user import size_scaled_lam
    from tasknet_edge.train.budget import USER_TRAIN_DEFAULTS

    build = model.build  # a file's path is relative to the recipe's folder already
    cuts = "\n".join(f"#   {c.path:<12} {'x'.join(map(str, c.shape))}" for c in model.cuts) or "#   (none found)"
    if data.splits:
        given = ", ".join(f"{s}/ ({n})" for s, n in data.splits.items())
        missing = [s for s in ("valid", "test") if s not in data.splits]
        made = []
        if "valid" in missing and model.weights and "test" in data.splits:  # layouts.valid_source
            missing.remove("valid")
            made.append("valid made from test (30% of it, stratified by class, seed 0: the network was trained on "
                        "train/, so it validates on images it never saw)")
        if missing:
            made.append(f"{' and '.join(missing)} made from train (10% of it, stratified by class, seed 0)")
        layout = f"# splits: {given} given by the files" + "".join(f"; {m}" for m in made)
    else:
        layout = "# splits: none in the files; made here: valid 10%, test 10%, stratified by class, seed 0"
    classes = ", ".join(_toml_str(c) for c in data.classes) if data.classes else None
    lines = [
        f"# tasknet recipe written by 'tasknet init' for {data.path.name} and {model.build}",
        "# Run it as it is:  tasknet pretrain THIS.toml  (measures the network; trains it when no weights are given)",
        "#                   tasknet train THIS.toml --scheme tasknet,task-agnostic --z 4",
        "",
        "[recipe]",
        f"name = {_toml_str(name)}",
        "",
        "[model]",
        f"build = {_toml_str(build)}        # called with [model] args; its output width is {model.width}",
        f"args = {{ {', '.join(f'{k} = {v}' for k, v in model.args.items())} }}" if model.args else "# args = { }",
        (f"weights = {_toml_str(_rel(model.weights, out_dir))}   # loaded as data (a state dict); measured, not "
         f"trained") if model.weights else "# weights = \"net.pt\"   # none given: 'tasknet pretrain' trains it",
        "cuts = \"auto\"                 # the network's distinct cut points (module path, feature map C x H x W):",
        cuts,
        "",
        "[data]",
        f"format = {_toml_str(data.format)}",
        f"path = {_toml_str(_rel(data.path, out_dir))}",
        f"input_shape = {data.input_shape}     # from the data (channels, height, width)",
        (f"classes = [{classes}]   # the class folders, in label order" if classes
         else f"# {data.num_classes} classes (labels 0..{data.num_classes - 1})"),
        layout,
        "# split = { valid = 0.1, test = 0.1, seed = 0 }",
        "",
        "# [train]: any 'tasknet train' option as a default; without epochs or steps each point trains",
        f"# {USER_TRAIN_DEFAULTS['steps']:,} optimizer steps (the epochs follow from the training split's size)",
        "# [sweep]: z = [...] and lam; without lam, lambda is 1 / (values per input): "
        f"{size_scaled_lam(tuple(data.input_shape)):g} here",
        "",
    ]
    return "\n".join(lines)


NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,63}")


def init_recipe(model_spec: str, data: str | Path, out: str | Path | None = None, *, weights: str | Path | None = None,
                name: str | None = None, force: bool = False) -> tuple[Path, DataFacts, ModelFacts]:
    """Inspect the data and the network and write the recipe file (nothing is written on a refusal)."""
    from tasknet_edge.store.artifacts import atomic_path

    if model_spec.count(":") != 1 or not all(model_spec.split(":")):
        raise UserError(f"--model {model_spec!r} must be FILE.py:FUNCTION (a function that builds the network)")
    file = Path(model_spec.split(":")[0])
    out_path = Path(out) if out is not None else file.parent / f"{name or file.stem}.toml"
    if out_path.suffix != ".toml":
        raise UserError(f"--out {str(out_path)!r} must be a .toml file")
    if out_path.exists() and not force:
        raise UserError(f"{str(out_path)!r} exists; give --force to overwrite it or another --out")
    out_dir = out_path.parent
    if file.suffix == ".py":
        if not file.is_file():
            raise UserError(f"--model file {str(file)!r} does not exist")
        if _rel(file, out_dir).startswith("../"):
            raise UserError(f"--out {str(out_path)!r}: a recipe's model file must be inside the recipe's folder; "
                            f"write it beside {str(file)!r} (the default) or in a folder above it")
    name = name or re.sub(r"[^A-Za-z0-9_-]", "-", file.stem)
    if not NAME.fullmatch(name):
        raise UserError(f"recipe name {name!r} must be letters, digits, '-' or '_', starting with a letter "
                        f"(give --name)")
    w = Path(weights) if weights is not None else None
    if w is not None and not w.is_file():
        raise UserError(f"--weights {str(w)!r} does not exist")
    data_path = Path(data)
    if not data_path.exists():
        raise UserError(f"--data {str(data_path)!r} does not exist")
    facts = inspect_data(data_path)
    spec = f"{_rel(file, out_dir)}:{model_spec.split(':')[1]}" if file.suffix == ".py" else model_spec
    mfacts = inspect_model(spec, w, out_dir.resolve(), facts)
    text = recipe_text(name, facts, mfacts, out_dir)
    with atomic_path(out_path) as tmp:
        tmp.write_text(text)
    return out_path, facts, mfacts
