"""The data a user already has, read into train / valid / test splits: a folder of images by class, ``.npz``
arrays, IDX files, and CSV time series cut into windows.

Splits are given by the files (any subset of ``train/``, ``valid/``, ``test/`` folders or arrays, the missing
ones carved from train: :mod:`tasknet_edge.data.layouts`) or made here, reproducibly: seeded and stratified by
class, so every class keeps its share in every split.  How they
were made goes into ``Splits.info["splits"]`` and from there into every manifest.  Every file is read as
data (images through Pillow, arrays with ``allow_pickle=False``, CSV as text); a problem is one
:class:`UserError` naming the file.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.data.input_files import check_npz, open_regular
from tasknet_edge.data.layouts import (
    SPLITS,
    check_fractions,
    complete_splits,
    find_split_dirs,
    stratified_split,
)
from tasknet_edge.data.splits import ArraySplit, Splits
from tasknet_edge.errors import UserError, one_line, reading

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff", ".webp")
FORMATS = ("image-folder", "npz", "idx", "csv-windows")
MAX_CLASSES = 10_000
MAX_CSV_BYTES = 1 << 30  # one log file; its rows are parsed into memory


def files_sha256(paths: Sequence[Path], root: Path | None = None) -> str:
    """One hash of many files: their names (relative to ``root``) and bytes, in sorted order."""
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(str(p.relative_to(root) if root else p.name).encode() + b"\0")
        with reading(p, "data file"), open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def _assemble(x: np.ndarray, y: np.ndarray, given: dict[str, np.ndarray] | None, split: dict[str, Any],
              where: str, stratify: bool = True,
              valid_from: str = "train") -> tuple[dict[str, ArraySplit], str, dict[str, Any]]:
    """Splits from arrays: the given index sets (the missing ones carved: ``complete_splits``), or a seeded
    split (stratified by class unless not); how they were made, and what was carved."""
    made: dict[str, Any] = {}
    if given is None:
        valid, test, seed = check_fractions(split, where)
        given = stratified_split(y if stratify else np.zeros(len(y), np.int64), valid, test, seed)
        how = f"made: {'stratified by class' if stratify else 'random'}, seed {seed}, valid {valid:g}, test {test:g}"
    else:
        given, how, made = complete_splits(y, given, split, where, valid_from)
    out = {s: ArraySplit(np.ascontiguousarray(x[i]), y[i]) for s, i in given.items()}
    for s in SPLITS:
        if len(out[s]) == 0:
            raise UserError(f"{where}: the {s} split is empty ({len(x)} samples in all)")
    return out, how, made


def _concat(xs: dict[str, np.ndarray], ys: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The splits' arrays end to end, and each split's index set into them."""
    order = [s for s in SPLITS if s in xs]
    n = np.cumsum([0] + [len(ys[s]) for s in order])
    return (np.concatenate([xs[s] for s in order]), np.concatenate([ys[s] for s in order]),
            {s: np.arange(n[i], n[i + 1]) for i, s in enumerate(order)})


def normalise(splits: dict[str, ArraySplit], norm: Any, where: str) -> tuple[dict[str, ArraySplit], dict[str, Any]]:
    """Per-channel normalisation: "none", "standardize" (mean and std of the train split, recorded) or
    explicit ``{mean = [...], std = [...]}`` (one value per channel, or one for all)."""
    if norm in (None, "none"):
        return splits, {"kind": "none"}
    c = splits["train"].x.shape[1]
    if norm == "standardize":
        x = splits["train"].x
        axes = tuple(i for i in range(x.ndim) if i != 1)
        mean = x.mean(axis=axes).astype(np.float32)
        std = x.std(axis=axes).astype(np.float32)
    elif isinstance(norm, dict) and set(norm) == {"mean", "std"}:
        mean = np.broadcast_to(np.asarray(norm["mean"], np.float32).reshape(-1), (c,)).copy() \
            if np.size(norm["mean"]) in (1, c) else None
        std = np.broadcast_to(np.asarray(norm["std"], np.float32).reshape(-1), (c,)).copy() \
            if np.size(norm["std"]) in (1, c) else None
        if mean is None or std is None:
            raise UserError(f"{where}: normalize.mean and normalize.std need 1 or {c} values (one per channel)")
    else:
        raise UserError(f"{where}: normalize must be 'none', 'standardize' or {{mean = [...], std = [...]}}, "
                        f"got {norm!r}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
        raise UserError(f"{where}: the normalisation has non-finite values (mean {mean}, std {std})")
    flat = np.flatnonzero(~(std > 1e-8))
    if flat.size:
        why = "is constant on the train split" if norm == "standardize" else f"has std {float(std[flat[0]]):g}"
        raise UserError(f"{where}: normalize: channel {int(flat[0])} {why}; a std must be > 0 (dividing by it "
                        f"would blow the inputs up)")
    shape = (1, c) + (1,) * (splits["train"].x.ndim - 2)
    out = {s: ArraySplit(((a.x - mean.reshape(shape)) / std.reshape(shape)).astype(np.float32), a.y)
           for s, a in splits.items()}
    return out, {"kind": "standardize" if norm == "standardize" else "given", "mean": mean.tolist(),
                 "std": std.tolist()}


def _check_shape(x: np.ndarray, input_shape: Sequence[int], where: str) -> None:
    if tuple(x.shape[1:]) != tuple(input_shape):
        raise UserError(f"{where}: one input is {tuple(x.shape[1:])}, the recipe declares input_shape "
                        f"{tuple(input_shape)}")
    if not np.all(np.isfinite(x)):
        raise UserError(f"{where}: the inputs hold NaN or infinite values")


def check_class_names(names: list[str], where: str) -> None:
    """At least 2 classes, each named once, not absurdly many."""
    if len(names) < 2:
        raise UserError(f"{where}: a classifier needs at least 2 classes, found {len(names)} "
                        f"({', '.join(names) or 'none'})")
    from collections import Counter

    dups = [n for n, k in Counter(names).items() if k > 1]
    if dups:
        raise UserError(f"{where}: class {dups[0]!r} is named {Counter(names)[dups[0]]} times in classes; each "
                        f"class needs exactly one name (one folder or label each)")
    if len(names) > MAX_CLASSES:
        raise UserError(f"{where}: {len(names)} classes is more than {MAX_CLASSES}")


# --------------------------------------------------------------------------------------------- formats


def folder_classes(root: Path) -> list[str]:
    """The class names of an image folder: its class folders (under the split folders, when it has them),
    sorted by name."""
    dirs = find_split_dirs(root)
    tops = dirs.values() if dirs else [root]
    return sorted({p.name for t in tops for p in t.iterdir() if p.is_dir() and not p.name.startswith(".")})


def infer_classes(spec: dict[str, Any], path: Path, where: str) -> tuple[int, list[str] | None]:
    """The number of classes (and their names, when the files name them) a ``[data]`` table's files hold,
    for a recipe that gives neither ``num_classes`` nor ``classes``: an image folder's class folders, an
    npz's largest label + 1."""
    fmt = spec.get("format")
    if not path.exists():
        raise UserError(f"{where}: data path {str(path)!r} does not exist (needed to infer the classes; or give "
                        f"[recipe] num_classes or [data] classes)")
    if fmt == "image-folder" and path.is_dir():
        names = folder_classes(path)
        check_class_names(names, f"image folder {str(path)!r}")
        return len(names), names
    if fmt == "npz" and path.is_file():
        with reading(path, "npz file"), np.load(path, allow_pickle=False) as f:
            ys = [f[k] for k in f.files if k == "y" or k.startswith("y_")]
        if not ys or not all(np.issubdtype(y.dtype, np.integer) and y.ndim == 1 and len(y) for y in ys):
            raise UserError(f"{where}: npz file {str(path)!r} has no integer labels y (or y_train ...) to count "
                            f"the classes from; give [recipe] num_classes")
        return int(max(int(y.max()) for y in ys)) + 1, None
    raise UserError(f"{where}: the classes of {fmt} data cannot be inferred before reading it; give [recipe] "
                    f"num_classes or [data] classes")


def load_image_folder(root: Path, input_shape: Sequence[int], classes: list[str] | None, split: dict[str, Any],
                      valid_from: str = "train") -> tuple[dict[str, ArraySplit], list[str], list[Path], str]:
    """``root/<class>/*.png`` (or ``root/{train,valid,test}/<class>/*``): RGB or grey images of exactly the
    declared size (checked on each header before decoding), pixels scaled to [0, 1] (16-bit ones from
    0..65535, palette ones through their palette).  Dotfiles (macOS ``._x.png``) are skipped and counted."""
    from tasknet_edge.data.input_files import read_image, scale_pixels

    if len(input_shape) != 3:
        raise UserError(f"image folder {str(root)!r}: input_shape must be [C, H, W], got {list(input_shape)}")
    c, h, w = (int(v) for v in input_shape)
    if c not in (1, 3):
        raise UserError(f"image folder {str(root)!r}: input_shape must have 1 (grey) or 3 (RGB) channels, got {c}")
    dirs = find_split_dirs(root)
    names = classes or folder_classes(root)
    check_class_names(names, f"image folder {str(root)!r}")
    odd = [n for n in names if not isinstance(n, str) or not n or "/" in n or n in (".", "..")]
    if odd:
        raise UserError(f"image folder {str(root)!r}: class {odd[0]!r} is not a folder name (classes name the "
                        f"folders directly inside it)")
    extra = sorted(set(folder_classes(root)) - set(names))
    if extra:  # never drop a class folder silently
        raise UserError(f"image folder {str(root)!r}: folder {extra[0]!r} is not one of [data] classes "
                        f"({', '.join(names)}); add it to classes or move it out")
    files: list[Path] = []
    hidden: list[Path] = []

    def read(top: Path) -> tuple[np.ndarray, np.ndarray]:
        xs, ys = [], []
        for k, name in enumerate(names):
            d = top / name
            found = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if d.is_dir() else []
            hidden.extend(p for p in found if p.name.startswith("."))
            paths = [p for p in found if not p.name.startswith(".")]
            if not paths:
                raise UserError(f"image folder {str(d)!r} holds no images ({', '.join(IMAGE_SUFFIXES)}); every "
                                f"class needs some")
            for p in paths:
                with reading(p, "image"):
                    a = scale_pixels(read_image(p, c, size=(w, h)))
                xs.append(a[None] if c == 1 else a.transpose(2, 0, 1))
                ys.append(k)
                files.append(p)
        return np.stack(xs).astype(np.float32), np.asarray(ys, np.int64)

    if dirs:
        parts = {s: read(d) for s, d in dirs.items()}
        x, y, given = _concat({s: p[0] for s, p in parts.items()}, {s: p[1] for s, p in parts.items()})
    else:
        x, y = read(root)
        given = None
    out, how, made = _assemble(x, y, given, split, f"image folder {str(root)!r}", valid_from=valid_from)
    if hidden:
        how += f"; {len(hidden)} hidden files skipped (e.g. {hidden[0].name})"
        print(f"note: image folder {str(root)!r}: skipped {len(hidden)} hidden files (dotfiles such as "
              f"{hidden[0].name!r}, e.g. macOS metadata)", file=sys.stderr)
    return out, names, files, (how, made)


def load_npz(path: Path, input_shape: Sequence[int], split: dict[str, Any], task: str = "classification",
             valid_from: str = "train") -> tuple[dict[str, ArraySplit], list[Path], str]:
    """An ``.npz`` with ``x`` and ``y`` (split here) or ``x_train, y_train, x_valid, y_valid, x_test, y_test``;
    ``y`` integer class labels (N,), or float targets (N,) / (N, M) for a regression."""
    try:
        with reading(path, "npz file"), open_regular(path, "npz file") as raw:
            check_npz(raw, f"npz file {str(path)!r}")
            with np.load(raw, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
    except UserError:
        raise
    except ValueError as e:
        raise UserError(one_line(f"npz file {str(path)!r} cannot be read as plain arrays: {e}")) from None
    except Exception as e:  # zipfile.BadZipFile and friends
        raise UserError(one_line(f"npz file {str(path)!r} is damaged or not an .npz: {type(e).__name__}: {e}")) from None
    where = f"npz file {str(path)!r}"
    keys = set(arrays)
    if {"x", "y"} <= keys:
        x, y, given = arrays["x"], arrays["y"], None
    elif {"x_train", "y_train"} <= keys:
        present = [s for s in SPLITS if f"x_{s}" in keys or f"y_{s}" in keys]
        for s in present:
            if f"x_{s}" not in keys or f"y_{s}" not in keys:
                raise UserError(f"{where} has {'x' if f'x_{s}' in keys else 'y'}_{s} but no "
                                f"{'y' if f'x_{s}' in keys else 'x'}_{s}; give both or neither")
            if len(arrays[f"x_{s}"]) != len(arrays[f"y_{s}"]):
                raise UserError(f"{where}: x_{s} has {len(arrays[f'x_{s}'])} samples, y_{s} {len(arrays[f'y_{s}'])}")
        x, y, given = _concat({s: arrays[f"x_{s}"] for s in present}, {s: arrays[f"y_{s}"] for s in present})
    else:
        raise UserError(f"{where} holds arrays {', '.join(sorted(keys)) or 'none'}; it needs x and y, or x_train and "
                        f"y_train (and optionally x_valid, y_valid, x_test, y_test)")
    if len(x) != len(y):
        raise UserError(f"{where}: x has {len(x)} samples, y has {len(y)}")
    if task == "regression":
        if not np.issubdtype(x.dtype, np.number) or not np.issubdtype(y.dtype, np.number) or y.ndim not in (1, 2) \
                or not (np.isfinite(x).all() and np.isfinite(y).all()):
            raise UserError(f"{where}: a regression needs numeric, finite x and targets y of shape (N,) or (N, M), "
                            f"got x {x.dtype}, y {y.dtype} {y.shape}")
        x = x.astype(np.float32)
        _check_shape(x, input_shape, where)
        # no classes to stratify by: one seeded random split
        out, how, made = _assemble(x, y.astype(np.float32), given, split, where, stratify=False,
                                   valid_from=valid_from)
        return out, [path], (how, made)
    if not np.issubdtype(x.dtype, np.number) or not np.issubdtype(y.dtype, np.integer) or y.ndim != 1:
        raise UserError(f"{where}: x must be numeric and y integer class labels of shape (N,), got x {x.dtype}, "
                        f"y {y.dtype} {y.shape}")
    x = x.astype(np.float32)
    if x.ndim == len(input_shape) and tuple(x.shape[1:]) == tuple(input_shape)[1:] and input_shape[0] == 1:
        x = x[:, None]  # (N, H, W) grey images
    _check_shape(x, input_shape, where)
    out, how, made = _assemble(x, y.astype(np.int64), given, split, where, valid_from=valid_from)
    return out, [path], (how, made)


def load_csv_windows(root: Path, columns: list[str], label_column: str, classes: list[str], window: int,
                     stride: int | None, split: dict[str, Any],
                     valid_from: str = "train") -> tuple[dict[str, ArraySplit], list[Path], str, dict]:
    """CSV logs (one file, or a folder of ``*.csv``, or ``train/ valid/ test/`` folders of them) with a column
    per sensor and a label per sample, cut into windows of ``window`` samples every ``stride`` samples.
    A window takes its samples' label; a window across a label change is dropped (counted).  Inputs are
    (channels, 1, window): a 1-D signal laid out as a one-row image, which the Edge TPU maps as CONV_2D."""
    if not isinstance(window, int) or isinstance(window, bool) or not 4 <= window <= 65536:
        raise UserError(f"csv-windows: window must be an integer in 4..65536, got {window!r}")
    stride = window if stride is None else stride
    if not isinstance(stride, int) or isinstance(stride, bool) or not 1 <= stride <= window:
        raise UserError(f"csv-windows: stride must be an integer in 1..{window}, got {stride!r}")
    check_class_names(classes, "csv-windows classes")
    dirs = find_split_dirs(root) if root.is_dir() else None
    tops: dict[str | None, Path] = dict(dirs) if dirs else {None: root}
    files: list[Path] = []
    parts: dict[str | None, tuple[list[np.ndarray], list[int]]] = {}
    dropped = 0
    for s, top in tops.items():
        paths = sorted(top.glob("*.csv")) if top.is_dir() else [top]
        if not paths:
            raise UserError(f"csv-windows: {str(top)!r} holds no .csv files")
        xs: list[np.ndarray] = []
        ys: list[int] = []
        for p in paths:
            values, labels = _read_csv(p, columns, label_column, classes)
            files.append(p)
            for start in range(0, len(labels) - window + 1, stride):
                lab = labels[start:start + window]
                if (lab != lab[0]).any():
                    dropped += 1
                    continue
                xs.append(values[start:start + window].T[:, None, :])
                ys.append(int(lab[0]))
        if not xs:
            raise UserError(f"csv-windows: {str(top)!r} gives no window of {window} samples with one label")
        parts[s] = (xs, ys)
    if dirs:
        x, y, given = _concat({s: np.stack(p[0]).astype(np.float32) for s, p in parts.items() if s},
                              {s: np.asarray(p[1], np.int64) for s, p in parts.items() if s})
    else:
        x = np.stack(parts[None][0]).astype(np.float32)
        y = np.asarray(parts[None][1], np.int64)
        given = None
    out, how, made = _assemble(x, y, given, split, f"csv-windows {str(root)!r}", valid_from=valid_from)
    return out, files, (how, made), {"windows_dropped_across_label_changes": dropped, "window": window, "stride": stride}


def _read_csv(path: Path, columns: list[str], label_column: str, classes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The sensor columns as float32 (T, C) and the labels as class indices (T,)."""
    raw = open_regular(path, "CSV file")
    if os.fstat(raw.fileno()).st_size > MAX_CSV_BYTES:
        raw.close()
        raise UserError(f"CSV file {str(path)!r} is larger than {MAX_CSV_BYTES:,} bytes; split the log")
    with reading(path, "CSV file"), io.TextIOWrapper(raw, newline="", encoding="utf-8", errors="strict") as f:
        try:
            rows = list(csv.reader(f))
        except (csv.Error, UnicodeDecodeError) as e:
            raise UserError(one_line(f"CSV file {str(path)!r} cannot be parsed: {e}")) from None
    if not rows:
        raise UserError(f"CSV file {str(path)!r} is empty")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in [*columns, label_column] if c not in header]
    if missing:
        raise UserError(f"CSV file {str(path)!r} has no column {', '.join(map(repr, missing))}; its columns: "
                        f"{', '.join(header)}")
    idx = [header.index(c) for c in columns]
    li = header.index(label_column)
    lookup = {c: k for k, c in enumerate(classes)}
    values = np.empty((len(rows) - 1, len(columns)), np.float32)
    labels = np.empty(len(rows) - 1, np.int64)
    for r, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise UserError(f"CSV file {str(path)!r}, line {r + 2}: {len(row)} fields, the header has {len(header)}")
        try:
            values[r] = [float(row[i]) for i in idx]
        except ValueError:
            raise UserError(f"CSV file {str(path)!r}, line {r + 2}: a sensor value is not a number "
                            f"({', '.join(row[i] for i in idx)})") from None
        lab = row[li].strip()
        if lab not in lookup:
            raise UserError(f"CSV file {str(path)!r}, line {r + 2}: label {lab!r} is not a class; valid: "
                            f"{', '.join(classes)}")
        labels[r] = lookup[lab]
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise UserError(f"CSV file {str(path)!r}, line {r + 2}: column {columns[c]!r} is {values[r, c]} "
                        f"({int(bad.sum())} missing or non-finite values); fill or drop them first")
    return values, labels


@dataclass
class _Read:
    """One data set as its format's reader left it: splits, class names, how the splits came, the files' hash."""

    parts: dict[str, ArraySplit]
    classes: list[str] | None
    how: tuple[Any, dict[str, Any]]
    digest: str
    extra: dict[str, Any] = field(default_factory=dict)


def _read_image_folder(spec: dict[str, Any], path: Path, input_shape: Sequence[int] | None, where: str, *,
                       valid_from: str, **_: Any) -> _Read:
    if not path.is_dir():
        raise UserError(f"{where}: an image folder must be a directory, {str(path)!r} is not")
    if input_shape is None:
        raise UserError(f"{where}: an image folder needs data.input_shape = [C, H, W]")
    parts, classes, files, how = load_image_folder(path, input_shape, spec.get("classes"), spec.get("split") or {},
                                                   valid_from)
    return _Read(parts, classes, how, files_sha256(files, path))


def _read_npz(spec: dict[str, Any], path: Path, input_shape: Sequence[int] | None, where: str, *, task: str,
              valid_from: str, **_: Any) -> _Read:
    if input_shape is None:
        raise UserError(f"{where}: npz data needs data.input_shape")
    parts, files, how = load_npz(path, input_shape, spec.get("split") or {}, task, valid_from)
    return _Read(parts, spec.get("classes"), how, files_sha256(files, path.parent))


def _read_idx(spec: dict[str, Any], path: Path, input_shape: Sequence[int] | None, where: str, *,
              num_classes: int | None, **_: Any) -> _Read:
    from tasknet_edge.data.idx import load_idx_dir

    shape = tuple(input_shape) if input_shape else None
    sp = load_idx_dir(path, num_classes=num_classes or 10, image_size=shape[1:] if shape else None)
    if shape is not None:
        _check_shape(sp.train.x, shape, f"IDX directory {str(path)!r}")
    return _Read({"train": sp.train, "valid": sp.valid, "test": sp.test}, spec.get("classes"),
                 (sp.info["splits"], {}), sp.sha256)


def _read_csv_windows(spec: dict[str, Any], path: Path, input_shape: Sequence[int] | None, where: str, *,
                      valid_from: str, **_: Any) -> _Read:
    columns, classes = spec.get("columns"), spec.get("classes")
    if not isinstance(columns, list) or not columns or not all(isinstance(c, str) for c in columns):
        raise UserError(f"{where}: csv-windows needs data.columns, a list of column names")
    if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
        raise UserError(f"{where}: csv-windows needs data.classes, the label values in class order")
    parts, files, how, extra = load_csv_windows(path, columns, str(spec.get("label_column", "label")), classes,
                                                spec.get("window", 64), spec.get("stride"), spec.get("split") or {},
                                                valid_from)
    if input_shape is not None:
        _check_shape(parts["train"].x, input_shape, where)
    return _Read(parts, classes, how, files_sha256(files, path if path.is_dir() else path.parent), extra)


_READERS = {"image-folder": _read_image_folder, "npz": _read_npz, "idx": _read_idx, "csv-windows": _read_csv_windows}


def _class_counts(parts: dict[str, ArraySplit], n_classes: int, where: str) -> dict[str, list[int]]:
    """Images per class in each split, once every label is checked to be a class index."""
    for s, p in parts.items():
        if len(p.y) and (p.y.min() < 0 or p.y.max() >= n_classes):
            raise UserError(f"{where}: {s} labels range over {int(p.y.min())}..{int(p.y.max())}; class indices must "
                            f"be in 0..{n_classes - 1}")
    counts = {s: np.bincount(p.y, minlength=n_classes).tolist() for s, p in parts.items()}
    if sum(1 for k in counts["train"] if k) < 2:
        raise UserError(f"{where}: the training split holds {sum(1 for k in counts['train'] if k)} class; a "
                        f"classifier needs at least 2")
    return counts


def load_user_data(spec: dict[str, Any], path: Path, input_shape: Sequence[int] | None, where: str,
                   num_classes: int | None = None, task: str = "classification",
                   valid_from: str = "train") -> tuple[Splits, list[str] | None]:
    """Read a recipe's ``[data]`` table from ``path`` into Splits (inputs normalised, splits recorded);
    returns the splits and the class names when the files name them.  ``valid_from``: where a missing
    validation split is carved from unless ``split.valid_from`` says (``layouts.valid_source``)."""
    fmt = spec.get("format")
    if fmt not in FORMATS:
        raise UserError(f"{where}: data.format {fmt!r} is not known; valid: {', '.join(FORMATS)}")
    if not path.exists():
        raise UserError(f"{where}: data path {str(path)!r} does not exist")
    r = _READERS[fmt](spec, path, input_shape, where, num_classes=num_classes, task=task, valid_from=valid_from)
    if task == "regression":
        return _regression_splits(spec, path, r.parts, r.how[0], r.digest, where), None
    classes = r.classes
    n_classes = num_classes or (len(classes) if classes else int(max(int(p.y.max()) for p in r.parts.values())) + 1)
    counts = _class_counts(r.parts, n_classes, where)
    parts, norm = normalise(r.parts, spec.get("normalize", "none"), where)
    how, made = r.how
    info = {"user_data": True, "format": fmt, "path": os.fspath(path.resolve()), "splits": how,
            **({"splits_made": made} if made else {}),
            "class_counts": counts, "normalisation": norm, **r.extra}
    if classes:
        info["classes"] = list(classes)
    if made.get("valid", {}).get("from") == "test":  # other splits of the same files: another data hash
        spec = {**spec, "split": {**(spec.get("split") or {}), "valid_from": "test"}}
    return _splits(spec, path, parts, fmt, r.digest, info), classes


def _regression_splits(spec: dict[str, Any], path: Path, parts: dict[str, ArraySplit], how: str, digest: str,
                       where: str) -> Splits:
    parts, norm = normalise(parts, spec.get("normalize", "none"), where)
    info = {"user_data": True, "format": "npz", "path": os.fspath(path.resolve()), "splits": how,
            "task": "regression", "target_shape": list(parts["train"].y.shape[1:]), "normalisation": norm}
    return _splits(spec, path, parts, "npz", digest, info)


def _splits(spec: dict[str, Any], path: Path, parts: dict[str, ArraySplit], fmt: str, digest: str,
            info: dict[str, Any]) -> Splits:
    name = spec.get("name") or (path.name if path.is_dir() else path.stem)
    # the arrays depend on the files and on how they are read (window, split, normalisation), not on where
    # the files are or what the data is called
    how_read = {k: v for k, v in spec.items() if k not in ("path", "name", "generator")}
    digest = hashlib.sha256((digest + json.dumps(how_read, sort_keys=True, default=str)).encode()).hexdigest()
    return Splits(parts["train"], parts["valid"], parts["test"], source=f"{fmt} {path.resolve()}",
                  sha256=digest, info=info, name=str(name))
