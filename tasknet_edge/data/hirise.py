"""Loader for the real HiRISE v3 landmark set (Zenodo 2538136), for users who have it.

Two layouts are accepted under ``data_dir``:

* the set's own: a ``labels-map-proj*.txt`` file of ``filename label`` lines (ids 0-7, see
  :data:`tasknet_edge.data.terrain.CLASSES`) or ``filename label split`` lines (the v3.2 release's
  ``..._train_val_test.txt``), and the images in ``map-proj-v3*/`` (or beside the file);
  optional ``train.txt`` / ``val.txt`` / ``test.txt`` files listing filenames fix the split;
* class folders: ``DIR/<class>/*.jpg|png``, where ``<class>`` is a class name (``dark dune``,
  ``dark_dune``, ``dark-dune``) or its index; optionally under ``DIR/train``, ``DIR/val`` and
  ``DIR/test``.

Without a given split, images are split 80/10/10 with a fixed seed *by landmark*: the set holds
six augmented copies of most landmarks (``-r90``, ``-fh``, ``-brt``, ...), and a split by image
would put copies of one landmark in both train and test.  Images become 8-bit grayscale, are
resized (area averaging) to ``size`` x ``size`` and replicated to 3 channels in [0, 1].  The
decoded arrays are cached (keyed by the file list, labels and sizes) so a second load is fast.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np

from tasknet_edge.data.splits import ArraySplit, Splits
from tasknet_edge.data.terrain import CLASSES, cache_dir, to_input
from tasknet_edge.errors import UserError, decode_errors

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
_AUG_SUFFIX = re.compile(r"-(r90|r180|r270|fh|fv|brt)$", re.IGNORECASE)
_SPLIT_NAMES = {"train": "train", "val": "valid", "valid": "valid", "validation": "valid", "test": "test"}
_LAYOUTS = ("expected either class folders DIR/<class name or index 0-7>/*.jpg|png "
            f"(classes: {', '.join(CLASSES)}) or the HiRISE v3 layout: labels-map-proj-v3.txt with "
            "'filename label' lines and a map-proj-v3/ image folder")


def _class_index(name: str) -> int | None:
    key = name.strip().lower().replace("_", " ").replace("-", " ")
    if key.isdigit() and int(key) < len(CLASSES):
        return int(key)
    return CLASSES.index(key) if key in CLASSES else None


def landmark_key(filename: str) -> str:
    """The landmark an image was cut from: its name without the set's augmentation suffix."""
    return _AUG_SUFFIX.sub("", Path(filename).stem)


def read_image(path: Path, size: int) -> np.ndarray:
    """Decode one image to uint8 grayscale ``size`` x ``size`` (area resize)."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            im = im.convert("L")
            if im.size != (size, size):
                im = im.resize((size, size), Image.Resampling.BOX)
            return np.asarray(im, dtype=np.uint8)
    except ImportError:  # no Pillow: matplotlib reads PNG on its own
        pass
    except Exception as e:  # PIL raises many types for a corrupt file
        raise UserError(f"cannot read image {str(path)!r}: {e}") from None
    if path.suffix.lower() != ".png":
        raise UserError(f"reading {path.suffix} images needs Pillow (pip install pillow); PNG works without it")
    import matplotlib.image as mpimg

    try:
        a = np.asarray(mpimg.imread(path), dtype=np.float64)
    except Exception as e:
        raise UserError(f"cannot read image {str(path)!r}: {e}") from None
    if a.ndim == 3:
        a = a[..., :3].mean(axis=2)
    if a.max() > 1.0:
        a = a / 255.0
    return np.round(area_resize(a, size) * 255.0).astype(np.uint8)


def area_resize(a: np.ndarray, size: int) -> np.ndarray:
    """Resize a 2-D array to ``size`` x ``size`` by averaging over each output pixel's footprint."""
    def weights(n: int) -> np.ndarray:
        edges = np.linspace(0, n, size + 1)
        lo, hi = edges[:-1, None], edges[1:, None]
        idx = np.arange(n)[None, :]
        w = np.clip(np.minimum(hi, idx + 1) - np.maximum(lo, idx), 0, None)
        return w / w.sum(axis=1, keepdims=True)

    return weights(a.shape[0]) @ a @ weights(a.shape[1]).T


def _from_labels_file(root: Path) -> list[tuple[Path, int, str | None]]:
    files = sorted(root.glob("labels-map-proj*.txt"))
    # the v3.2 release has both; the one with a split column wins
    files.sort(key=lambda p: ("train_val_test" not in p.name, p.name))
    labels = files[0]
    img_dirs = [d for d in sorted(root.glob("map-proj*")) if d.is_dir()]
    img_dir = img_dirs[0] if img_dirs else root
    entries: list[tuple[Path, int, str | None]] = []
    for n, line in enumerate(labels.read_text(errors="replace").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (2, 3) or not parts[1].isdigit() or int(parts[1]) >= len(CLASSES):
            raise UserError(f"{labels.name} line {n}: expected 'filename label' (label 0-{len(CLASSES) - 1}) "
                            f"or 'filename label split', got {line.strip()[:80]!r}")
        split = None
        if len(parts) == 3:
            split = _SPLIT_NAMES.get(parts[2].lower())
            if split is None:
                raise UserError(f"{labels.name} line {n}: split must be train, val or test, got {parts[2]!r}")
        entries.append((img_dir / parts[0], int(parts[1]), split))
    if not entries:
        raise UserError(f"{labels} lists no images; {_LAYOUTS}")
    missing = [p for p, _, _ in entries if not p.is_file()]
    if missing:
        raise UserError(f"{len(missing)} image(s) listed in {labels.name} are missing from {img_dir}, "
                        f"e.g. {missing[0].name!r}")
    # optional split files listing filenames
    split_files = {s: root / f"{name}.txt" for name, s in _SPLIT_NAMES.items() if (root / f"{name}.txt").is_file()}
    if split_files and all(s is None for _, _, s in entries):
        where: dict[str, str] = {}
        for s, f in split_files.items():
            for line in f.read_text(errors="replace").splitlines():
                if line.split():
                    where[Path(line.split()[0]).name] = s
        entries = [(p, y, where.get(p.name)) for p, y, _ in entries]
        unassigned = sum(s is None for _, _, s in entries)
        if unassigned:
            raise UserError(f"{unassigned} image(s) in {labels.name} are in none of "
                            f"{', '.join(sorted(f.name for f in split_files.values()))}")
    return entries


def _class_dirs(root: Path) -> list[tuple[Path, int]]:
    return [(d, i) for d in sorted(root.iterdir()) if d.is_dir() and (i := _class_index(d.name)) is not None]


def _from_class_folders(root: Path) -> list[tuple[Path, int, str | None]]:
    entries: list[tuple[Path, int, str | None]] = []
    split_roots = [(root / d.name, s) for d in sorted(root.iterdir()) if d.is_dir()
                   and (s := _SPLIT_NAMES.get(d.name.lower())) is not None]
    for base, split in split_roots or [(root, None)]:
        for d, label in _class_dirs(base):
            entries += [(p, label, split) for p in sorted(d.iterdir()) if p.suffix.lower() in IMAGE_EXTS]
    return entries


def _assign_splits(entries: list[tuple[Path, int, str | None]], seed: int) -> list[str]:
    """The given split of each entry, else a seeded 80/10/10 split by landmark."""
    if all(s is not None for _, _, s in entries):
        return [s for _, _, s in entries]  # type: ignore[misc]
    keys = sorted({landmark_key(p.name) for p, _, _ in entries})
    if len(keys) < 3:
        raise UserError(f"need images of at least 3 landmarks to split 80/10/10, found {len(keys)}")
    order = np.random.default_rng(seed).permutation(len(keys))
    n_val = max(1, round(0.1 * len(keys)))
    n_test = max(1, round(0.1 * len(keys)))
    split_of = {}
    for rank, k in enumerate(order):
        split_of[keys[k]] = "test" if rank < n_test else "valid" if rank < n_test + n_val else "train"
    return [split_of[landmark_key(p.name)] for p, _, _ in entries]


def load_hirise(data_dir: str | Path, size: int = 64, seed: int = 0, cache: Path | None = None) -> Splits:
    """The HiRISE v3 set (or any directory in one of the two layouts) as train/valid/test splits."""
    root = Path(data_dir).expanduser()
    if not root.is_dir():
        raise UserError(f"--data-dir {str(root)!r} is not a directory; {_LAYOUTS}")
    if any(root.glob("labels-map-proj*.txt")):
        entries, layout = _from_labels_file(root), "labels file"
    else:
        entries, layout = _from_class_folders(root), "class folders"
    if not entries:
        raise UserError(f"no labelled images in {str(root)!r}; {_LAYOUTS}")
    splits = _assign_splits(entries, seed)

    h = hashlib.sha256(f"hirise-loader-v1 size={size} seed={seed}\n".encode())
    for (p, y, _), s in zip(entries, splits, strict=True):
        h.update(f"{p.relative_to(root)}\t{y}\t{s}\t{p.stat().st_size}\n".encode())
    digest = h.hexdigest()
    cache_path = (cache or cache_dir()) / f"hirise-{size}px-{digest[:16]}.npz"
    images: np.ndarray | None = None
    if cache_path.exists():
        try:
            with np.load(cache_path) as f:
                images = f["x"] if f["x"].shape == (len(entries), size, size) else None
        except (OSError, KeyError, ValueError, *decode_errors()):  # damaged or truncated: read the images again
            images = None
    if images is None:
        images = np.stack([read_image(p, size) for p, _, _ in entries])
        from tasknet_edge.store.artifacts import atomic_path

        try:
            with atomic_path(cache_path) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, x=images)
        except OSError:
            pass  # caching is an optimisation; an unwritable cache dir is not the user's error here
    labels = np.array([y for _, y, _ in entries], dtype=np.int64)
    split_arr = np.array(splits)
    out = {}
    for s in ("train", "valid", "test"):
        m = split_arr == s
        if not m.any():
            raise UserError(f"the {s} split of {str(root)!r} is empty; give images for train, val and test")
        out[s] = ArraySplit(to_input(images[m]), labels[m])
    counts = {s: np.bincount(out[s].y, minlength=len(CLASSES)).tolist() for s in out}
    return Splits(train=out["train"], valid=out["valid"], test=out["test"],
                  source=f"HiRISE v3 images from {root} ({layout})", sha256=digest, name="hirise-v3",
                  info={"synthetic": False, "user_data": True, "classes": list(CLASSES), "layout": layout, "class_counts": counts,
                        "split": "given" if all(s is not None for _, _, s in entries) else
                        f"seeded 80/10/10 by landmark (seed {seed})"})
