"""A user's recipe, outside the package: a TOML file for the common case, a Python file or an installed
plugin for anything more.  Every command takes one exactly as it takes a built-in recipe's name.

A TOML recipe (all paths relative to the file)::

    [recipe]
    name = "fashion"                      # letters, digits, '-', '_'; keys the stored task model
    display_name = "Fashion-MNIST"        # tables and plots (default: name)
    summary = "..."

    [model]
    build = "my_net.py:build"             # or "package.module:function"; called with [model.args]
    args = { num_classes = 10 }
    weights = "my_net.pt"                 # optional: a state dict of a network trained already
    # or, instead of build/args/weights, a saved program (trained already; no source needed):
    # program = "my_net.pt2"              # torch.export (cut by module path) or TorchScript (not cut)
    cuts = ["layer1", "layer2"]           # module paths, or "auto" (default: distinct block outputs,
                                          # tasknet_edge.cut_points)

    [data]
    format = "idx"                        # image-folder | npz | idx | csv-windows
    path = "/usr/share/datasets/fashion-mnist"   # --data-dir overrides it
    input_shape = [1, 28, 28]
    normalize = "none"                    # none | standardize | {mean = [...], std = [...]}
    split = { valid = 0.1, test = 0.1, seed = 0 }   # for the splits the files do not give (carved from train)
    # classes = [...]                     # else [recipe] num_classes, else counted from the class folders

    [pretrain]  epochs, lr, batch_size, weight_decay, label_smoothing, augment (none|shift|fliprot)
    [train]     any 'tasknet train' option (epochs, steps, temperature, ...): the recipe's defaults
                (without epochs or steps: tasknet_edge.budget.USER_TRAIN_DEFAULTS, a budget in steps)
    [codec]     channels, hidden, out_activation (none|sigmoid), norm
    [sweep]     z = [1, 3, 8], lam = 0.01

Safety: a config is data.  The only code that runs is what it names explicitly (``build``, a data
``generator``), and those must be a Python file the config points at or an installed, non-standard-library
module; weights load with ``weights_only=True``; a ``program`` loads with ``torch.jit.load`` /
``torch.export.load`` (:mod:`tasknet_edge.programs`), which run no Python from the file.  Every problem is one :class:`UserError` naming the file.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import re
import sys
import tomllib
from functools import cached_property
from pathlib import Path
from typing import Any

from tasknet_edge.budget import user_train_defaults
from tasknet_edge.errors import UserError, one_line
from tasknet_edge.recipes.base import Recipe, Splits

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
    "codec": {"channels": (list,), "hidden": (int,), "out_activation": (str,), "norm": (bool,)},
    "sweep": {"z": (list,), "lam": (float, int)},
}
REQUIRED = {"recipe": ("name",), "model": (), "data": ("format",)}
AUGMENTS = ("none", "shift", "fliprot")
PRETRAIN_DEFAULTS = {"epochs": 6, "lr": 3e-3, "batch_size": 128, "weight_decay": 1e-4, "augment": "none"}


def _type_names(types: tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "true or false", list: "a list",
             dict: "a table"}
    return " or ".join(names.get(t, t.__name__) for t in types)


def check_config(cfg: dict[str, Any], where: str) -> None:
    """Unknown or misspelt keys, missing keys and wrong types: one line naming the key and what is valid."""
    from tasknet_edge.options import cli_fields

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
    model = cfg["model"]
    if ("build" in model) == ("program" in model):
        raise UserError(f"{where}: [model] needs exactly one of 'build' (a module:function) or 'program' (a saved "
                        f"TorchScript / torch.export file)" + (", not both" if "build" in model else ""))
    if "program" in model and ("weights" in model or "args" in model):
        raise UserError(f"{where}: [model] program carries its own weights and architecture; drop "
                        f"{' and '.join(repr(k) for k in ('weights', 'args') if k in model)}")
    if not NAME.fullmatch(cfg["recipe"]["name"]):
        raise UserError(f"{where}: [recipe] name {cfg['recipe']['name']!r} must be letters, digits, '-' or '_' "
                        f"(starting with a letter, at most 64)")
    task = cfg["recipe"].get("task", "classification")
    if task != "classification":
        raise UserError(f"{where}: [recipe] task {task!r} is not supported by a config recipe; valid: "
                        f"classification (write a Python recipe for others)")
    aug = cfg.get("pretrain", {}).get("augment", "none")
    if aug not in AUGMENTS:
        raise UserError(f"{where}: [pretrain] augment {aug!r}; valid: {', '.join(AUGMENTS)}")
    shape = cfg["data"].get("input_shape")
    if shape is not None and not (1 <= len(shape) <= 3 and all(isinstance(d, int) and 0 < d <= 65536 for d in shape)):
        raise UserError(f"{where}: [data] input_shape must be 1 to 3 positive integers, got {shape!r}")


def resolve_callable(spec: str, base: Path, where: str, what: str):
    """``file.py:function`` (relative to ``base``) or ``package.module:function`` -> the function.

    Standard-library and built-in modules are refused: a config names the user's code, nothing else."""
    if spec.count(":") != 1 or not all(spec.split(":")):
        raise UserError(f"{where}: {what} {spec!r} must be 'module:function' or 'file.py:function'")
    mod_name, func = spec.split(":")
    try:
        if mod_name.endswith(".py"):
            path = (base / mod_name).resolve()
            if not path.is_file():
                raise UserError(f"{where}: {what} file {str(path)!r} does not exist")
            module = import_file(path)
        else:
            top = mod_name.split(".")[0]
            if top in sys.stdlib_module_names or top in sys.builtin_module_names or not re.fullmatch(
                    r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", mod_name):
                raise UserError(f"{where}: {what} {spec!r} names a standard-library module; a config may only "
                                f"point at the user's own code (a .py file or an installed package)")
            module = importlib.import_module(mod_name)
    except UserError:
        raise
    except SyntaxError as e:
        raise UserError(one_line(f"{where}: {what} {spec!r} does not import: SyntaxError in {e.filename} "
                                 f"line {e.lineno}: {e.msg}")) from None
    except Exception as e:  # an import that fails for any reason is the user's to fix
        raise UserError(one_line(f"{where}: {what} {spec!r} does not import: {type(e).__name__}: {e}")) from None
    fn = getattr(module, func, None)
    if fn is None or not callable(fn):
        raise UserError(f"{where}: {what} {spec!r}: module {mod_name!r} has no function {func!r}")
    return fn


class ConfigRecipe(Recipe):
    """A recipe declared in a TOML file (see the module docstring for the keys)."""

    any_module_path = True

    def __init__(self, path: str | Path, cfg: dict[str, Any] | None = None, source: str | None = None):
        self.path = Path(path).resolve()
        self.where = str(path)
        if cfg is None:
            try:
                with open(self.path, "rb") as f:
                    cfg = tomllib.load(f)
            except FileNotFoundError:
                raise UserError(f"recipe file {str(path)!r} does not exist") from None
            except tomllib.TOMLDecodeError as e:
                raise UserError(one_line(f"recipe file {str(path)!r} is not valid TOML: {e}")) from None
            except (OSError, UnicodeDecodeError) as e:
                raise UserError(one_line(f"recipe file {str(path)!r} cannot be read: {e}")) from None
        check_config(cfg, self.where)
        self.cfg = cfg
        self.base = self.path.parent
        r, m, d = cfg["recipe"], cfg["model"], cfg["data"]
        self.name = r["name"]
        self._ref = str(self.path)
        self._display_name = r.get("display_name")
        self.source = source or f"file {self.path}"
        self.summary = r.get("summary", f"user recipe from {self.path.name}")
        self.task = "classification"
        self.expected_accuracy = r.get("expected_accuracy")
        self.weights_file = (self.base / m["weights"]).resolve() if m.get("weights") else None
        if self.weights_file is not None and not self.weights_file.is_file():
            raise UserError(f"{self.where}: [model] weights file {str(self.weights_file)!r} does not exist")
        self.program_kind: str | None = None
        self._program_checked = False
        if m.get("program"):
            from tasknet_edge.programs import program_kind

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
        codec = dict(cfg.get("codec", {}))
        if "channels" in codec:
            codec["channels"] = tuple(codec["channels"])
        self.codec_kwargs = codec
        sweep = cfg.get("sweep", {})
        if "z" in sweep:
            self.default_zs = tuple(sweep["z"])
        if "lam" in sweep:
            self.default_lam = float(sweep["lam"])
        self._builder = resolve_callable(m["build"], self.base, self.where, "[model] build") if "build" in m else None

    def _classes(self, num_classes: int | None, classes: list[str] | None) -> tuple[int, str]:
        """The class count: given, the class list's length, or inferred from the data files (the default
        data path's class folders or labels); and where it came from."""
        from tasknet_edge.user_data import check_class_names, infer_classes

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
            from tasknet_edge.programs import check_batch_free, load_program

            model, _ = load_program(self.program_file, self.where)
            if not self._program_checked:  # the file is the same each time (its hash is the identity)
                check_batch_free(model, self.input_shape, f"{self.where}: [model] program {str(self.program_file)!r}")
                self._program_checked = True
            return model
        try:
            model = self._builder(**self.cfg["model"].get("args", {}))
        except UserError:
            raise
        except Exception as e:
            raise UserError(one_line(f"{self.where}: [model] build {self.cfg['model']['build']!r} failed: "
                                     f"{type(e).__name__}: {e}")) from None
        if not isinstance(model, nn.Module):
            raise UserError(f"{self.where}: [model] build {self.cfg['model']['build']!r} returned "
                            f"{type(model).__name__}, not a torch nn.Module")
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
        from tasknet_edge.programs import has_module_stacks
        from tasknet_edge.split import auto_cuts

        model = self.build_task_model()
        if self.program_file is None and not has_module_stacks(model):
            from tasknet_edge.cut_points import auto_cut_points

            points = auto_cut_points(model, self.input_shape)
            self.cut_shapes = {c.path: list(c.shape) for c in points}
            return [c.path for c in points]
        return auto_cuts(model, self.input_shape)

    def cuts(self, model=None) -> list[str]:
        return self._cuts

    def load_data(self, data_dir: str | Path | None = None) -> Splits:
        from tasknet_edge.user_data import load_user_data

        d = self.cfg["data"]
        if data_dir is not None:
            path = Path(data_dir)
        elif d.get("path"):
            path = self.base / d["path"]
        elif d.get("generator"):
            gen = resolve_callable(d["generator"], self.base, self.where, "[data] generator")
            path = Path(gen(**d.get("generator_args", {})))
        else:
            raise UserError(f"{self.where}: [data] needs a path (or a generator), or pass --data-dir")
        data, classes = load_user_data(d, path, self.input_shape, self.where, self.num_classes)
        if data_dir is None and d.get("generator"):
            data.info["user_data"] = False  # the recipe's own (generated) data
            data.info["generator"] = d["generator"]
        if data_dir is not None and d.get("name") and data.name == d["name"]:
            data.name = path.resolve().name  # other data than the recipe's own: named after its folder
        if classes and self.classes is None:
            self.classes = classes
        return data

    def describe(self) -> dict[str, Any]:
        described = super().describe()  # lists the cuts first (and so finds their shapes, for "auto")
        return {**described, "cut_shapes": getattr(self, "cut_shapes", None), "classes": self.classes,
                "classes_from": self.classes_from,
                "file": str(self.path), "config": self.cfg,
                "weights_sha256": self.weights_sha256()}


def import_file(path: Path):
    """Import the Python file the user pointed at (once per process), under a name of its own."""
    name = f"tasknet_user_{hashlib.sha256(str(path).encode()).hexdigest()[:16]}"
    module = sys.modules.get(name)
    if module is None:
        s = importlib.util.spec_from_file_location(name, path)
        if s is None or s.loader is None:
            raise UserError(f"{str(path)!r} cannot be imported as Python")
        module = importlib.util.module_from_spec(s)
        sys.modules[name] = module
        try:
            s.loader.exec_module(module)
        except BaseException:
            sys.modules.pop(name, None)
            raise
    return module


def load_python_recipe(path: str | Path) -> Recipe:
    """A Python recipe file: it defines ``RECIPE``, a :class:`Recipe` (the user pointed at the file)."""
    p = Path(path).resolve()
    if not p.is_file():
        raise UserError(f"recipe file {str(path)!r} does not exist")
    try:
        module = import_file(p)
    except UserError:
        raise
    except SyntaxError as e:
        raise UserError(one_line(f"recipe file {str(path)!r} does not import: SyntaxError line {e.lineno}: "
                                 f"{e.msg}")) from None
    except Exception as e:
        raise UserError(one_line(f"recipe file {str(path)!r} does not import: {type(e).__name__}: {e}")) from None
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
    except Exception as e:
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
