"""What a TOML recipe's ``[model] build`` and ``[data] generator`` may name, and how they are found.

Exactly three kinds, nothing else:

- ``file.py:function``: a function in a Python file inside the config's own folder (the path resolved,
  symlinks followed: a ``..``, an absolute path or a symlink that leads out of the folder is refused);
- a **built-in** of this package (:data:`BUILTINS`, e.g. ``tasknet_edge.data.sensors:sensor_cnn``);
- a **registered factory**: the name of an entry point an installed plugin declares in group
  ``tasknet_edge.models`` (``build``) or ``tasknet_edge.generators`` (``generator``), as plugins register
  recipes.

Never an arbitrary ``module:function``: installed packages re-export functions that run commands or unpickle
files.  :func:`check_spec` validates a spec without importing or running anything (what reading a recipe
does); :func:`load_callable` imports it, when the recipe is used to build or to generate data.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import re
import sys
from pathlib import Path
from typing import Any, Literal

from tasknet_edge.errors import UserError, one_line

Kind = Literal["build", "generator"]
ENTRY_POINT_GROUPS: dict[str, str] = {"build": "tasknet_edge.models", "generator": "tasknet_edge.generators"}
# built-in -> the keyword arguments a config may give it (simulate's out_dir, say, would let a config replace
# any folder it names)
BUILTINS: dict[str, dict[str, tuple[str, ...]]] = {
    "build": {"tasknet_edge.data.sensors:sensor_cnn": ("channels", "num_classes", "width"),
              "tasknet_edge.models.backbones:efficientnet_lite0": ("num_classes", "image_size", "batch_norm_momentum",
                                                            "dropout_rate", "drop_connect_rate", "pixel_scale")},
    "generator": {"tasknet_edge.data.sensors:simulate": ("window",)},
}
FUNCTION = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _entry_points(kind: Kind) -> dict[str, Any]:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUPS[kind])}


def _valid(kind: Kind) -> str:
    eps = sorted(_entry_points(kind))
    return (f"a function in a .py file inside the config's folder ('net.py:build'), a built-in "
            f"({', '.join(BUILTINS[kind])}) or a factory registered in entry-point group "
            f"{ENTRY_POINT_GROUPS[kind]!r} ({', '.join(eps) if eps else 'none installed'})")


def confined_file(name: str, base: Path, where: str, what: str) -> Path:
    """``name`` resolved against ``base``, which it must not leave (``..``, absolute paths, symlinks)."""
    root = base.resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise UserError(one_line(f"{where}: {what} {name!r} is outside the config's folder {str(root)!r} (it "
                                 f"resolves to {str(path)!r}); a config may only point at files beside it", 1000))
    if not path.is_file():
        raise UserError(f"{where}: {what} file {str(path)!r} does not exist (or is not a regular file)")
    return path


def check_spec(spec: str, base: Path, kind: Kind, where: str) -> tuple[str, Any]:
    """What ``spec`` names -- ("file", path), ("builtin", "module:function") or ("plugin", entry point) --
    checked without importing anything."""
    what = "[model] build" if kind == "build" else "[data] generator"
    if spec in BUILTINS[kind]:
        return "builtin", spec
    if ":" not in spec:
        eps = _entry_points(kind)
        if spec in eps:
            return "plugin", eps[spec]
        raise UserError(one_line(f"{where}: {what} {spec!r} is not a registered factory; valid: {_valid(kind)}", 600))
    file, _, func = spec.rpartition(":")
    if not file.endswith(".py") or not FUNCTION.fullmatch(func):
        raise UserError(one_line(f"{where}: {what} {spec!r} is not allowed (a config never names an arbitrary "
                                 f"module:function); valid: {_valid(kind)}", 600))
    return "file", confined_file(file, base, where, what)


def import_error(e: BaseException, who: str) -> BaseException:
    """The one-line error for a user's file that failed to import (``who`` names it); a UserError or a
    KeyboardInterrupt stays as it is."""
    if isinstance(e, (UserError, KeyboardInterrupt)):
        return e
    if isinstance(e, SyntaxError):
        return UserError(one_line(f"{who} does not import: SyntaxError in {e.filename} line {e.lineno}: {e.msg}"))
    if isinstance(e, SystemExit):
        return UserError(f"{who} called sys.exit({one_line(repr(e.code), 40)}) while it was imported")
    if isinstance(e, Exception):  # an import that fails for any reason is the user's to fix
        return UserError(one_line(f"{who} does not import: {type(e).__name__}: {e}"))
    return e


def load_callable(spec: str, base: Path, kind: Kind, where: str):
    """The function ``spec`` names (imported now); every failure, ``sys.exit`` included, is one line."""
    what = "[model] build" if kind == "build" else "[data] generator"
    how, target = check_spec(spec, base, kind, where)
    try:
        if how == "plugin":
            fn = target.load()
        elif how == "builtin":
            mod, _, attr = target.partition(":")
            fn = getattr(importlib.import_module(mod), attr)
        else:
            fn = getattr(import_file(target), spec.rpartition(":")[2], None)
    except BaseException as e:
        raise import_error(e, f"{where}: {what} {spec!r}") from None
    if fn is None or not callable(fn):
        raise UserError(f"{where}: {what} {spec!r}: no function {spec.rpartition(':')[2]!r} there")
    return fn


def call(fn, kwargs: dict[str, Any], spec: str, what: str, where: str):
    """``fn(**kwargs)``: any failure of the user's function, ``sys.exit`` included, is one line.  A built-in
    takes only the arguments :data:`BUILTINS` lists for it."""
    allowed = {**BUILTINS["build"], **BUILTINS["generator"]}.get(spec)
    extra = sorted(set(kwargs) - set(allowed)) if allowed is not None else []
    if extra:
        raise UserError(f"{where}: {what} {spec!r} takes no argument {extra[0]!r} from a config; valid: "
                        f"{', '.join(allowed)}")
    try:
        return fn(**kwargs)
    except UserError:
        raise
    except SystemExit as e:
        raise UserError(f"{where}: {what} {spec!r} called sys.exit({one_line(repr(e.code), 40)})") from None
    except Exception as e:
        raise UserError(one_line(f"{where}: {what} {spec!r} failed: {type(e).__name__}: {e}")) from None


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
        # no __pycache__ in the user's folder: a refused recipe leaves it as it was
        dont_write, sys.dont_write_bytecode = sys.dont_write_bytecode, True
        try:
            s.loader.exec_module(module)
        except BaseException:
            sys.modules.pop(name, None)
            raise
        finally:
            sys.dont_write_bytecode = dont_write
    return module
