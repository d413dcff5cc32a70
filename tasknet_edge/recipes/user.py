"""A user's recipe, outside the package: a TOML file for the common case, a Python file or an installed
plugin for anything more.  Every command takes one exactly as it takes a built-in recipe's name.

A TOML recipe (all paths relative to the file)::

    [recipe]
    name = "fashion"                      # letters, digits, '-', '_'; keys the stored task model
    task = "classification"               # or "regression": float targets (npz), MSE, no accuracy
    display_name = "Fashion-MNIST"        # tables and plots (default: name)
    summary = "..."

    [model]
    build = "my_net.py:build"             # a file in this folder, a built-in or a registered factory name
    args = { num_classes = 10 }
    weights = "my_net.pt"                 # optional: a state dict of a network trained already
    # or, instead of build/args/weights, a saved program (trained already; no source needed):
    # program = "my_net.pt2"              # torch.export (cut by module path) or TorchScript (not cut)
    cuts = ["layer1", "layer2"]           # module paths, or "auto" (default: distinct block outputs,
                                          # tasknet_edge.split.cut_points)

    [data]
    format = "idx"                        # image-folder | npz | idx | csv-windows
    path = "/usr/share/datasets/fashion-mnist"   # --data-dir overrides it
    input_shape = [1, 28, 28]
    normalize = "none"                    # none | standardize | {mean = [...], std = [...]}
    split = { valid = 0.1, test = 0.1, seed = 0 }   # for the splits the files do not give (carved from train;
                                          # with weights given and a test split, valid is 30% of test:
                                          # valid_from = "train" | "test" says which)
    # classes = [...]                     # else [recipe] num_classes, else counted from the class folders

    [pretrain]  epochs, lr, batch_size, weight_decay, label_smoothing, augment (none|shift|fliprot)
    [train]     any 'tasknet train' option (epochs, steps, temperature, ...): the recipe's defaults
                (without epochs or steps: tasknet_edge.train.budget.USER_TRAIN_DEFAULTS, a budget in steps)
    [codec]     channels, hidden, out_activation (none|sigmoid), norm, depth (over the Codec's defaults; without
                a [codec] table, image inputs get USER_IMAGE_CODEC, a codec that reads photos well)
    [sweep]     z = [1, 3, 8], lam = 0.01 (without lam: size_scaled_lam of input_shape)

Safety: a config is data.  Reading one imports nothing; the only code that runs is what it names
(``build``, a data ``generator``), when the network is built or the data generated, and that must be a file
inside the config's folder, a built-in or a registered factory (:mod:`tasknet_edge.recipes.callables`);
weights load with ``weights_only=True``; a ``program``'s archive is checked before ``torch.export.load``
(:mod:`tasknet_edge.models.program_archive`).  Every value is bounded (:mod:`tasknet_edge.recipes.config_bounds`).
Every problem is one :class:`UserError` naming the file.
"""

from __future__ import annotations

import math
import re
import tomllib
from functools import cached_property
from pathlib import Path
from typing import Any

from tasknet_edge.data.splits import Splits
from tasknet_edge.errors import UserError, one_line
from tasknet_edge.recipes.base import Recipe
from tasknet_edge.recipes.callables import call, check_spec, import_error, import_file, load_callable
from tasknet_edge.recipes.config_bounds import MAX_RECIPE_BYTES, check_depth, check_input_shape, check_tables
from tasknet_edge.train.budget import user_train_defaults

NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,63}")
SCHEMA: dict[str, dict[str, tuple[type, ...]]] = {
    "recipe": {"name": (str,), "display_name": (str,), "summary": (str,), "task": (str,), "num_classes": (int,),
               "expected_accuracy": (float, int)},
    "model": {"build": (str,), "program": (str,), "args": (dict,), "weights": (str,), "cuts": (str, list)},
    "data": {"format": (str,), "path": (str,), "generator": (str,), "generator_args": (dict,),
             "input_shape": (list,), "name": (str,), "classes": (list,), "normalize": (str, dict),
             "split": (dict,), "columns": (list,), "label_column": (str,), "window": (int,), "stride": (int,)},
    "pretrain": {"epochs": (int,), "lr": (float, int), "batch_size": (int,), "weight_decay": (float, int),
                 "label_smoothing": (float, int), "augment": (str,), "max_shift": (int,)},
    "train": {},  # checked against the TrainOptions schema
    "codec": {"channels": (list,), "hidden": (int,), "out_activation": (str,), "norm": (bool,),
              "depth": (int,)},
    "sweep": {"z": (list,), "lam": (float, int)},
}
REQUIRED = {"recipe": ("name",), "model": (), "data": ("format",)}
AUGMENTS = ("none", "shift", "fliprot")
PRETRAIN_DEFAULTS = {"epochs": 6, "lr": 3e-3, "batch_size": 128, "weight_decay": 1e-4, "augment": "none"}
# The codec of a recipe file's image inputs (H and W > 1) without a [codec] table: at Z = 4 on the input
# the encoder alone must read the photo as well as f does, which the library's narrow (16, 32) one did not;
# wider, with batch norms (folded away at export).  docs/figures/first_hour.json.  1-D windows keep the
# library's codec.  ([codec] depth = 2 reads photos better but trains slower: in the first hour's 10 minutes
# it could train fewer steps only, which cost more at a cut than it gained on the input.)
USER_IMAGE_CODEC = {"channels": (32, 64, 64), "hidden": 256, "norm": True}


def size_scaled_lam(input_shape: tuple[int, ...]) -> float:
    """lambda of a recipe file without [sweep] lam: 1 / (values per input), to one significant digit.

    The reconstruction term sums the squared error over the input's values, so a fixed lambda weighs it more
    the larger the input (0.01 on 32 x 32 photos: about half the objective; on 3 x 224 x 224 it would be
    nearly all of it); 1 / n weighs it as the per-value MSE, whatever the input's size (MNIST's 784 pixels and
    32 x 32: 0.001; 4 x 64 sensor windows: 0.004; 3 x 224 x 224: 7e-06).  docs/figures/first_hour.json."""
    return float(f"{1 / math.prod(input_shape):.0e}")


def _type_names(types: tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "true or false", list: "a list",
             dict: "a table"}
    return " or ".join(names.get(t, t.__name__) for t in types)


def _check_keys(cfg: dict[str, Any], where: str) -> None:
    """Every table known, the required ones present, every key known and of its type."""
    from tasknet_edge.train.options import cli_fields

    train_keys = {n for n, _, _ in cli_fields()} - {"data_dir"}
    unknown = sorted(set(cfg) - set(SCHEMA))
    if unknown:
        raise UserError(f"{where}: unknown table [{unknown[0]}]; valid: {', '.join('[' + s + ']' for s in SCHEMA)}")
    for table, keys in REQUIRED.items():
        if table not in cfg:
            raise UserError(f"{where}: missing table [{table}] (it needs {', '.join(keys) or 'build or program'})")
        for k in keys:
            if k not in cfg[table]:
                raise UserError(f"{where}: [{table}] has no {k!r} (required)")
    for table, body in cfg.items():
        if not isinstance(body, dict):
            raise UserError(f"{where}: {table!r} must be a table [{table}]")
        valid = train_keys if table == "train" else set(SCHEMA[table])
        for k, v in body.items():
            if k not in valid:
                raise UserError(f"{where}: unknown key {k!r} in [{table}]; valid: {', '.join(sorted(valid))}")
            types = SCHEMA[table].get(k)
            if types and not (isinstance(v, types) and not (isinstance(v, bool) and bool not in types)):
                raise UserError(f"{where}: [{table}] {k} must be {_type_names(types)}, got {one_line(repr(v), 60)}")


def _check_model(model: dict[str, Any], where: str) -> None:
    """A network is built by a function or read from a saved program, never both."""
    if ("build" in model) == ("program" in model):
        raise UserError(f"{where}: [model] needs exactly one of 'build' (a function: file.py:name, a built-in "
                        f"or a registered factory) or 'program' (a saved TorchScript / torch.export file)"
                        + (", not both" if "build" in model else ""))
    if "program" in model and ("weights" in model or "args" in model):
        raise UserError(f"{where}: [model] program carries its own weights and architecture; drop "
                        f"{' and '.join(repr(k) for k in ('weights', 'args') if k in model)}")


def check_config(cfg: dict[str, Any], where: str) -> None:
    """Unknown or misspelt keys, missing keys and wrong types: one line naming the key and what is valid."""
    from tasknet_edge.recipes.task_kinds import check_task

    check_depth(cfg, where)
    _check_keys(cfg, where)
    _check_model(cfg["model"], where)
    if not NAME.fullmatch(cfg["recipe"]["name"]):
        raise UserError(f"{where}: [recipe] name {cfg['recipe']['name']!r} must be letters, digits, '-' or '_' "
                        f"(starting with a letter, at most 64)")
    task = cfg["recipe"].get("task", "classification")
    check_task(task, f"{where}: [recipe]")
    if task == "regression" and cfg["data"].get("format") != "npz":
        raise UserError(f"{where}: a regression recipe reads its float targets from npz data (format = 'npz'), "
                        f"not {cfg['data'].get('format')!r}")
    aug = cfg.get("pretrain", {}).get("augment", "none")
    if aug not in AUGMENTS:
        raise UserError(f"{where}: [pretrain] augment {aug!r}; valid: {', '.join(AUGMENTS)}")
    shape = cfg["data"].get("input_shape")
    if shape is not None:
        check_input_shape(shape, cfg["data"]["format"], where)
    check_tables(cfg, where)


def read_config(path: str | Path, resolved: Path) -> dict[str, Any]:
    """The TOML table of a recipe file, read as bounded bytes from a regular file."""
    # here, not at the top: input_files imports numpy, which reading a recipe does not need
    from tasknet_edge.data.input_files import read_regular

    try:
        text = read_regular(resolved, MAX_RECIPE_BYTES, f"recipe file {str(path)!r}")
        return tomllib.loads(text.decode("utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise UserError(one_line(f"recipe file {str(path)!r} is not valid TOML: {e}")) from None
    except RecursionError:
        raise UserError(f"recipe file {str(path)!r} nests arrays or tables too deeply to read (a recipe "
                        f"needs a few levels)") from None
    except UnicodeDecodeError as e:
        raise UserError(one_line(f"recipe file {str(path)!r} cannot be read: {e}")) from None


class ConfigRecipe(Recipe):
    """A recipe declared in a TOML file (see the module docstring for the keys)."""

    any_module_path = True

    def __init__(self, path: str | Path, cfg: dict[str, Any] | None = None, source: str | None = None):
        self.path = Path(path).resolve()
        self.where = str(path)
        if cfg is None:
            cfg = read_config(path, self.path)
        check_config(cfg, self.where)
        self.cfg = cfg
        self.base = self.path.parent
        r, m, d = cfg["recipe"], cfg["model"], cfg["data"]
        self.name = r["name"]
        self._ref = str(self.path)
        self._display_name = r.get("display_name")
        self.source = source or f"file {self.path}"
        self.summary = r.get("summary", f"user recipe from {self.path.name}")
        self.task = r.get("task", "classification")
        self.expected_accuracy = r.get("expected_accuracy")
        self.weights_file = (self.base / m["weights"]).resolve() if m.get("weights") else None
        if self.weights_file is not None and not self.weights_file.is_file():
            raise UserError(f"{self.where}: [model] weights file {str(self.weights_file)!r} does not exist")
        self.program_kind: str | None = None
        self._program_checked = False
        if m.get("program"):
            from tasknet_edge.models.programs import program_kind

            # a program is a network trained already: its own file is its weights (measured, never pre-trained)
            self.program_file = self.weights_file = (self.base / m["program"]).resolve()
            self.program_kind = program_kind(self.program_file, self.where)
        shape = d.get("input_shape")
        if shape is None and d["format"] == "csv-windows" and d.get("columns"):
            shape = [len(d["columns"]), 1, d.get("window", 64)]
        if shape is None:
            raise UserError(f"{self.where}: [data] needs input_shape (e.g. [1, 28, 28])")
        self.input_shape = tuple(shape)
        classes = d.get("classes")
        self.classes = list(classes) if classes else None
        self.num_classes, self.classes_from = self._classes(r.get("num_classes"), self.classes)
        self.pretrain_kwargs = {**PRETRAIN_DEFAULTS, **cfg.get("pretrain", {})}
        self.train_defaults = user_train_defaults(cfg.get("train", {}))
        images = len(self.input_shape) == 3 and min(self.input_shape[1:]) > 1
        codec = dict(cfg["codec"] if "codec" in cfg else USER_IMAGE_CODEC if images else {})
        if images and "codec" not in cfg and d.get("normalize", "none") == "none":
            # pixels in [0, 1]: a sigmoid keeps x_hat where f was trained, so f's gradient guides the decoder
            codec["out_activation"] = "sigmoid"
        if "channels" in codec:
            codec["channels"] = tuple(codec["channels"])
        self.codec_kwargs = codec
        sweep = cfg.get("sweep", {})
        if "z" in sweep:
            self.default_zs = tuple(sweep["z"])
        self.default_lam = float(sweep["lam"]) if "lam" in sweep else size_scaled_lam(self.input_shape)
        # checked now, imported only when the network is built: reading a recipe runs nothing it names
        if "build" in m:
            check_spec(m["build"], self.base, "build", self.where)
        if d.get("generator"):
            check_spec(d["generator"], self.base, "generator", self.where)
        self._model_checked = False

    def _classes(self, num_classes: int | None, classes: list[str] | None) -> tuple[int, str]:
        """The class count: given, the class list's length, or inferred from the data files (the default
        data path's class folders or labels); and where it came from.  A regression has none."""
        from tasknet_edge.data.user import check_class_names, infer_classes

        if self.task == "regression":
            return 0, "a regression (no classes)"
        d = self.cfg["data"]
        if classes is not None:
            if not all(isinstance(c, str) and c for c in classes):
                raise UserError(f"{self.where}: [data] classes must be non-empty strings, got {one_line(classes, 80)}")
            check_class_names(classes, f"{self.where}: [data]")
            if num_classes is not None and num_classes != len(classes):
                raise UserError(f"{self.where}: [recipe] num_classes = {num_classes} but [data] classes names "
                                f"{len(classes)}; give one of them, or make them agree")
            return len(classes), "[data] classes"
        if num_classes is not None:
            if not 2 <= num_classes <= 10_000:
                raise UserError(f"{self.where}: [recipe] num_classes must be in 2..10000, got {num_classes}")
            return num_classes, "[recipe] num_classes"
        if not d.get("path"):
            raise UserError(f"{self.where}: give [recipe] num_classes or [data] classes (there is no [data] path "
                            f"to infer them from)")
        n, names = infer_classes(d, self.base / d["path"], self.where)
        self.classes = names
        return n, "inferred from the data files"

    def architecture_id(self) -> str:
        import json

        if self.program_file is not None:
            return json.dumps({"program": self.program_kind, "sha256": self.weights_sha256()}, sort_keys=True)
        return json.dumps({"build": self.cfg["model"]["build"], "args": self.cfg["model"].get("args", {})},
                          sort_keys=True)

    def build_task_model(self, image_size: int | None = None):
        from torch import nn

        if self.program_file is not None:
            from tasknet_edge.models.programs import check_batch_free, load_program

            model, _ = load_program(self.program_file, self.where)
            if not self._program_checked:  # the file is the same each time (its hash is the identity)
                check_batch_free(model, self.input_shape, f"{self.where}: [model] program {str(self.program_file)!r}")
                self._program_checked = True
            return model
        spec = self.cfg["model"]["build"]
        fn = load_callable(spec, self.base, "build", self.where)
        model = call(fn, self.cfg["model"].get("args", {}), spec, "[model] build", self.where)
        if not isinstance(model, nn.Module):
            raise UserError(f"{self.where}: [model] build {spec!r} returned {type(model).__name__}, not a torch "
                            f"nn.Module")
        if not self._model_checked:  # the same spec and args build the same architecture each time
            from tasknet_edge.models.programs import check_task_output

            check_task_output(model, self.input_shape, f"{self.where}: [model] build {spec!r}")
            self._model_checked = True
        return model

    @cached_property
    def _cuts(self) -> list[str]:
        spec = self.cfg["model"].get("cuts", "auto")
        if isinstance(spec, list):
            if not all(isinstance(c, str) and c for c in spec):
                raise UserError(f"{self.where}: [model] cuts must be module paths (strings), got {spec!r}")
            if spec and self.program_kind == "torchscript":
                raise UserError(f"{self.where}: [model] cuts: a TorchScript program cannot be cut (it runs whole "
                                f"on the server); give cuts = [] or save the model with torch.export")
            return list(spec)
        if spec != "auto":
            raise UserError(f"{self.where}: [model] cuts must be a list of module paths or 'auto', got {spec!r}")
        from tasknet_edge.models.programs import has_module_stacks
        from tasknet_edge.split.cut_points import auto_cuts

        model = self.build_task_model()
        if self.program_file is None and not has_module_stacks(model):
            from tasknet_edge.split.cut_points import auto_cut_points

            points = auto_cut_points(model, self.input_shape)
            self.cut_shapes = {c.path: list(c.shape) for c in points}
            return [c.path for c in points]
        return auto_cuts(model, self.input_shape)

    def cuts(self, model=None) -> list[str]:
        return self._cuts

    def load_data(self, data_dir: str | Path | None = None) -> Splits:
        from tasknet_edge.data.user import load_user_data

        d = self.cfg["data"]
        if data_dir is not None:
            path = Path(data_dir)
        elif d.get("path"):
            path = self.base / d["path"]
        elif d.get("generator"):
            gen = load_callable(d["generator"], self.base, "generator", self.where)
            out = call(gen, d.get("generator_args", {}), d["generator"], "[data] generator", self.where)
            if not isinstance(out, (str, Path)):
                raise UserError(f"{self.where}: [data] generator {d['generator']!r} returned {type(out).__name__}, "
                                f"not the path of the data it wrote")
            path = Path(out)
        else:
            raise UserError(f"{self.where}: [data] needs a path (or a generator), or pass --data-dir")
        # a network trained elsewhere most likely saw the whole train folder: validate on images it never saw
        data, classes = load_user_data(d, path, self.input_shape, self.where, self.num_classes, task=self.task,
                                       valid_from="test" if self.weights_file is not None else "train")
        if data_dir is None and d.get("generator"):
            data.info["user_data"] = False  # the recipe's own (generated) data
            data.info["generator"] = d["generator"]
        if data_dir is not None and d.get("name") and data.name == d["name"]:
            data.name = path.resolve().name  # other data than the recipe's own: named after its folder
        if classes and self.classes is None:
            self.classes = classes
        return data

    def declared_cuts(self) -> list[str] | str:
        spec = self.cfg["model"].get("cuts", "auto")
        return self._cuts if isinstance(spec, list) else spec

    def describe(self, resolve: bool = False) -> dict[str, Any]:
        described = super().describe(resolve)  # resolved: the cuts listed first (and so their shapes, for "auto")
        return {**described, "cut_shapes": getattr(self, "cut_shapes", None), "classes": self.classes,
                "classes_from": self.classes_from,
                "file": str(self.path), "config": self.cfg,
                "weights_sha256": self.weights_sha256()}


def load_python_recipe(path: str | Path) -> Recipe:
    """A Python recipe file: it defines ``RECIPE``, a :class:`Recipe` (the user pointed at the file)."""
    p = Path(path).resolve()
    if not p.is_file():
        raise UserError(f"recipe file {str(path)!r} does not exist")
    try:
        module = import_file(p)
    except BaseException as e:
        raise import_error(e, f"recipe file {str(path)!r}") from None
    rec = getattr(module, "RECIPE", None)
    if isinstance(rec, type) and issubclass(rec, Recipe):
        rec = rec()
    if not isinstance(rec, Recipe):
        raise UserError(f"recipe file {str(path)!r}: RECIPE must be a tasknet_edge Recipe, got {type(rec).__name__}")
    if not NAME.fullmatch(rec.name or ""):
        raise UserError(f"recipe file {str(path)!r}: RECIPE.name {rec.name!r} must be letters, digits, '-' or '_'")
    rec._ref = str(p)  # type: ignore[attr-defined]
    rec.source = f"file {p}"
    return rec


ENTRY_POINT_GROUP = "tasknet_edge.recipes"


def plugin_entry_points() -> dict[str, Any]:
    """Installed plugins: entry points of group ``tasknet_edge.recipes`` (name -> entry point)."""
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def load_plugin(ep) -> Recipe:
    """An entry point's object: a Recipe, a Recipe subclass, a function returning one, or a TOML path."""
    dist = getattr(getattr(ep, "dist", None), "name", None) or "?"
    try:
        obj = ep.load()
    except (Exception, SystemExit) as e:
        raise UserError(one_line(f"recipe plugin {ep.name!r} ({ep.value}, from {dist}) does not load: "
                                 f"{type(e).__name__}: {e}")) from None
    if isinstance(obj, type) and issubclass(obj, Recipe):
        obj = obj()
    elif callable(obj) and not isinstance(obj, Recipe):
        obj = obj()
    if isinstance(obj, (str, Path)) and str(obj).endswith(".toml"):
        obj = ConfigRecipe(obj, source=f"plugin {dist}")
    if not isinstance(obj, Recipe):
        raise UserError(f"recipe plugin {ep.name!r} ({ep.value}) gives {type(obj).__name__}, not a Recipe")
    if not isinstance(obj, ConfigRecipe):
        obj._ref = ep.name  # type: ignore[attr-defined]
    obj.source = f"plugin {dist}"
    return obj
