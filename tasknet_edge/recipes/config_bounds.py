"""Bounds on every value of a TOML recipe, checked when it is read (before anything is built or written):
nesting depth, plain TOML values only (no datetimes) in ``args``, ``[pretrain]``, ``[codec]`` and ``[sweep]``
ranges, and ``input_shape`` against its data format and a memory budget."""

from __future__ import annotations

import math
from typing import Any

from tasknet_edge.errors import UserError, one_line

MAX_DEPTH = 16  # tables and arrays inside each other; a recipe needs 4
MAX_RECIPE_BYTES = 1 << 20
# one input as float32 must stay below 64 MiB: a batch of them, f's activations and the codec's are many times that
MAX_INPUT_ELEMENTS = 1 << 24
MAX_ZS = 64
MAX_CLASSES = 10_000  # as many as an image folder may name
PLAIN = (str, int, float, bool)


def check_depth(obj: Any, where: str) -> None:
    """Nesting at most MAX_DEPTH deep (walked without recursion)."""
    stack = [(obj, 0)]
    while stack:
        o, d = stack.pop()
        if d > MAX_DEPTH:
            raise UserError(f"{where}: values nested more than {MAX_DEPTH} levels deep; a recipe needs a few")
        if isinstance(o, dict):
            stack += [(v, d + 1) for v in o.values()]
        elif isinstance(o, list):
            stack += [(v, d + 1) for v in o]


def check_plain(value: Any, where: str, key: str) -> None:
    """Strings, numbers, booleans and lists / tables of them: what a function's keyword arguments can be
    (a TOML date or time is not)."""
    if isinstance(value, dict):
        for k, v in value.items():
            check_plain(v, where, f"{key}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            check_plain(v, where, f"{key}[{i}]")
    elif not isinstance(value, PLAIN):
        raise UserError(one_line(f"{where}: {key} is a TOML {type(value).__name__} ({value}); give a string, number, "
                                 f"boolean, array or table"))
    elif isinstance(value, float) and not math.isfinite(value):
        raise UserError(f"{where}: {key} is {value}; give a finite number")


def _int(where: str, key: str, v: Any, low: int, high: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
        raise UserError(f"{where}: {key} must be an integer in {low}..{high}, got {one_line(repr(v), 60)}")


def _num(where: str, key: str, v: Any, low: float, high: float, low_open: bool = False, high_open: bool = False) -> None:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) \
        and (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise UserError(f"{where}: {key} must be a number in {span}, got {one_line(repr(v), 60)}")


INPUT_SHAPES = {"image-folder": "[C, H, W] with C = 1 (grey) or 3 (RGB)", "idx": "[1, H, W]",
                "csv-windows": "[channels, 1, window]", "npz": "1 to 3 positive integers"}


def check_input_shape(shape: Any, fmt: str, where: str) -> None:
    ok = isinstance(shape, list) and 1 <= len(shape) <= 3 and all(
        isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)
    if ok and fmt == "image-folder":
        ok = len(shape) == 3 and shape[0] in (1, 3)
    elif ok and fmt in ("idx", "csv-windows"):
        ok = len(shape) == 3 and shape[0 if fmt == "idx" else 1] == 1
    if not ok:
        raise UserError(one_line(f"{where}: [data] input_shape {shape!r} does not fit format {fmt!r}; it needs "
                                 f"{INPUT_SHAPES.get(fmt, INPUT_SHAPES['npz'])}"))
    n = math.prod(shape)
    if n > MAX_INPUT_ELEMENTS:
        raise UserError(f"{where}: [data] input_shape {shape} is {n:,} values per input ({4 * n / 2**30:.1f} GiB as "
                        f"float32); at most {MAX_INPUT_ELEMENTS:,} (64 MiB) per input")


def check_tables(cfg: dict[str, Any], where: str) -> None:
    """``[recipe]`` numbers, ``[model] args``, ``[data] generator_args``, ``[pretrain]``, ``[codec]`` and
    ``[sweep]`` values."""
    r = cfg["recipe"]
    if "num_classes" in r:
        _int(where, "[recipe] num_classes", r["num_classes"], 2, MAX_CLASSES)
    if "expected_accuracy" in r:
        _num(where, "[recipe] expected_accuracy", r["expected_accuracy"], 0, 1)
    check_plain(cfg["model"].get("args", {}), where, "[model] args")
    check_plain(cfg["data"].get("generator_args", {}), where, "[data] generator_args")
    _check_pretrain(cfg.get("pretrain", {}), where)
    _check_codec(cfg.get("codec", {}), where)
    _check_sweep(cfg.get("sweep", {}), where)


def _check_pretrain(p: dict[str, Any], where: str) -> None:
    for key, (low, high) in {"epochs": (1, 1000), "batch_size": (1, 65536), "max_shift": (0, 64)}.items():
        if key in p:
            _int(where, f"[pretrain] {key}", p[key], low, high)
    if "lr" in p:
        _num(where, "[pretrain] lr", p["lr"], 0, 10, low_open=True)
    if "weight_decay" in p:
        _num(where, "[pretrain] weight_decay", p["weight_decay"], 0, 1)
    if "label_smoothing" in p:
        _num(where, "[pretrain] label_smoothing", p["label_smoothing"], 0, 1, high_open=True)


def _check_codec(c: dict[str, Any], where: str) -> None:
    if "channels" in c:
        ch = c["channels"]
        if not 1 <= len(ch) <= 6:
            raise UserError(f"{where}: [codec] channels must list 1 to 6 layer widths, got {one_line(repr(ch), 60)}")
        for i, v in enumerate(ch):
            _int(where, f"[codec] channels[{i}]", v, 1, 1024)
    if "hidden" in c:
        _int(where, "[codec] hidden", c["hidden"], 1, 65536)
    if "depth" in c:
        _int(where, "[codec] depth", c["depth"], 1, 4)
    if c.get("out_activation", "none") not in ("none", "sigmoid"):
        raise UserError(f"{where}: [codec] out_activation {c['out_activation']!r}; valid: none, sigmoid")


def _check_sweep(s: dict[str, Any], where: str) -> None:
    if "z" in s:
        zs = s["z"]
        if not 1 <= len(zs) <= MAX_ZS:
            raise UserError(f"{where}: [sweep] z must list 1 to {MAX_ZS} bottleneck sizes, got {len(zs)}")
        for i, v in enumerate(zs):
            _int(where, f"[sweep] z[{i}]", v, 1, MAX_INPUT_ELEMENTS)
        if len(set(zs)) != len(zs):
            raise UserError(f"{where}: [sweep] z lists a size twice: {zs}")
    if "lam" in s:
        _num(where, "[sweep] lam", s["lam"], 0, 1e6)
