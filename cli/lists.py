"""Comma-separated lists on the command line (``--z 1,2,3``, ``--scheme a,b``), read strictly: an empty
list or an empty item is an error, never a silent default."""

from __future__ import annotations

import math

from tasknet_edge.errors import UserError

MAX_ITEMS = 64  # more values than any sweep needs; a longer list is a typo or an accident


def _items(text: str, what: str) -> list[str]:
    items = [v.strip() for v in str(text).split(",")]
    if not any(items):
        raise UserError(f"the {what} list is empty")
    if not all(items):
        raise UserError(f"the {what} list {text!r} has an empty item")
    if len(items) > MAX_ITEMS:
        raise UserError(f"the {what} list has {len(items)} values; at most {MAX_ITEMS}")
    return items


def split_names(text: str, what: str = "name") -> list[str]:
    return _items(text, what)


def parse_int_list(text: str, what: str = "Z", minimum: int = 1) -> list[int]:
    try:
        vals = [int(v) for v in _items(text, what)]
    except ValueError:
        raise UserError(f"{what} must be a comma-separated list of integers, got {text!r}") from None
    bad = [v for v in vals if v < minimum]
    if bad:
        raise UserError(f"{what} must be >= {minimum}, got {bad[0]}")
    return vals


def parse_float_list(text: str, what: str = "lambda") -> list[float]:
    try:
        vals = [float(v) for v in _items(text, what)]
    except ValueError:
        raise UserError(f"{what} must be a comma-separated list of numbers, got {text!r}") from None
    for v in vals:
        if not math.isfinite(v) or v < 0:
            raise UserError(f"{what} must be >= 0 and finite, got {v}")
    return vals
