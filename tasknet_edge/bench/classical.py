"""What a user would send without tasknet: each input as one JPEG, WebP or PNG file, decoded on the server
and given to the same frozen task network f.  Every figure tasknet reports should be read against this.

Sizes are the encoded file lengths (headers included), one file per input, as a robot would send them;
the encoders are Pillow's with the options that give the smallest standard file (JPEG with optimised
Huffman tables, WebP at its slowest/best method, PNG optimised).  An optional downsampling (``scale`` < 1)
shrinks the image before coding and the server scales it back up before f.

Choices are made on the validation split and only reported on the test split: which setting is "the
smallest within 1 point of uncompressed" is decided by validation accuracy and validation bytes.

Learned points (tasknet's int8 and categorical messages, the task-agnostic VAE) come from a sweep
directory through :data:`POINT_SOURCES`, a list of functions, so that a new kind of payload (entropy-coded
messages, not built yet) adds one source and is drawn and compared with the rest.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.codec import message as msg
from tasknet_edge.errors import UserError, choices
from tasknet_edge.store.artifacts import atomic_path

TOLERANCE = 0.01  # "within 1 point of uncompressed accuracy"


@dataclass(frozen=True)
class ImageFormat:
    """One classical format: its Pillow name, its quality knob (None: lossless) and the save options used."""

    name: str
    pil: str  # Pillow's format name
    quality_range: tuple[int, int] | None
    default_qualities: tuple[int, ...]
    options: tuple[tuple[str, Any], ...] = ()
    display: str = ""


# JPEG quality 0 is libjpeg's quality 1, so the range starts at 1; WebP 0 is its own (smallest) setting.
# Default qualities are dense where MNIST's "within 1 point" answer lies (JPEG 30-50, WebP 0-5), so the
# smallest classical code is not missed between two coarse steps.
FORMATS: dict[str, ImageFormat] = {f.name: f for f in (
    ImageFormat("jpeg", "JPEG", (1, 100), (1, 5, 10, 20, 30, 35, 40, 50, 75, 90), (("optimize", True),), "JPEG"),
    ImageFormat("webp", "WEBP", (0, 100), (0, 1, 2, 3, 4, 5, 10, 20, 30, 50, 75, 90), (("method", 6),), "WebP"),
    ImageFormat("png", "PNG", None, (), (("optimize", True),), "PNG"),
)}


@dataclass(frozen=True)
class Setting:
    """One way to code an input: a format, its quality (None for PNG) and the side scale before coding."""

    fmt: str
    quality: int | None = None
    scale: float = 1.0

    @property
    def label(self) -> str:
        q = "" if self.quality is None else f" q{self.quality}"
        return f"{self.fmt}{q}" + ("" if self.scale == 1 else f" x{self.scale:g}")


def settings(formats: Sequence[str], qualities: dict[str, Sequence[int]] | None = None,
             scales: Sequence[float] = (1.0,)) -> list[Setting]:
    """Every (format, quality, scale) to measure; unknown formats and out-of-range qualities are UserErrors."""
    qualities = dict(qualities or {})
    fmts = list(dict.fromkeys(formats))
    if not fmts:
        raise UserError("no image format given; valid: " + ", ".join(FORMATS))
    for f in fmts + list(qualities):
        if f not in FORMATS:
            raise choices("image format", f, list(FORMATS))
    for s in scales:
        if not (isinstance(s, int | float) and math.isfinite(s) and 0 < s <= 1):
            raise UserError(f"scale {s!r} is out of range; give a side scale in (0, 1] (0.5 halves each side)")
    out = []
    for f in fmts:
        spec = FORMATS[f]
        qs = list(qualities.get(f, spec.default_qualities))
        if spec.quality_range is None:
            if f in qualities:
                raise UserError(f"{f} is lossless and has no quality; leave out its quality list")
            qs = [None]
        else:
            lo, hi = spec.quality_range
            if not qs:
                raise UserError(f"{f} quality list is empty; give integers in {lo}..{hi}")
            bad = [q for q in qs if not isinstance(q, int) or not lo <= q <= hi]
            if bad:
                raise UserError(f"{f} quality {bad[0]!r} is out of range; give integers in {lo}..{hi}")
        out += [Setting(f, q, float(s)) for s in dict.fromkeys(scales) for q in dict.fromkeys(qs)]
    return out


# ----------------------------------------------------------------------------------------------- pixels


@dataclass(frozen=True)
class PixelLayout:
    """How float inputs map to 8-bit images: ``x = pixel / scale``, and whether channels are one grey plane."""

    scale: float  # 255 or 256 (the classic MNIST pickle stores k/256)
    channels: int  # channels of the task net's input
    grey: bool  # all channels equal: the image is one grey plane (sent as L, replicated after decoding)
    exact: bool  # the inputs are exactly on that 8-bit grid (lossless formats then reproduce them exactly)


def layout(x: np.ndarray) -> PixelLayout:
    """Find the 8-bit grid of float inputs (N, C, H, W) in [0, 1]; 1 or 3 channels."""
    if x.ndim != 4 or x.shape[1] not in (1, 3):
        raise UserError(f"image codecs need inputs (N, 1 or 3, H, W); got {tuple(x.shape)}")
    grey = x.shape[1] == 1 or bool(np.array_equal(x[:, :1], x[:, 1:2]) and np.array_equal(x[:, :1], x[:, 2:3]))
    for s in (255.0, 256.0):
        v = x * np.float32(s)
        if float(v.max(initial=0)) <= 255.5 and float(np.abs(v - np.round(v)).max(initial=0)) < 1e-3:
            return PixelLayout(s, x.shape[1], grey, True)
    return PixelLayout(255.0, x.shape[1], grey, False)


def to_pixels(x: np.ndarray, lay: PixelLayout) -> np.ndarray:
    """Float inputs -> uint8 images (N, H, W) for grey, (N, H, W, 3) for colour."""
    v = np.clip(np.round(x * np.float32(lay.scale)), 0, 255).astype(np.uint8)
    return v[:, 0] if lay.grey else np.ascontiguousarray(v.transpose(0, 2, 3, 1))


def from_pixels(p: np.ndarray, lay: PixelLayout) -> np.ndarray:
    """uint8 images -> the task net's float input (N, C, H, W)."""
    x = p.astype(np.float32) / np.float32(lay.scale)
    x = np.repeat(x[:, None], lay.channels, axis=1) if lay.grey else x.transpose(0, 3, 1, 2)
    return np.ascontiguousarray(x)


def encode(img: np.ndarray, s: Setting) -> bytes:
    """One uint8 image (H, W) or (H, W, 3) as the bytes of one file."""
    from PIL import Image

    im = Image.fromarray(img)
    if s.scale != 1:
        h, w = img.shape[:2]
        im = im.resize((max(1, round(w * s.scale)), max(1, round(h * s.scale))), Image.Resampling.LANCZOS)
    spec = FORMATS[s.fmt]
    kw = dict(spec.options)
    if s.quality is not None:
        kw["quality"] = s.quality
    buf = io.BytesIO()
    im.save(buf, format=spec.pil, **kw)
    return buf.getvalue()


def decode(data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """The server side: a file's bytes -> a uint8 image of ``shape`` (scaled back up when it was shrunk)."""
    from PIL import Image

    im = Image.open(io.BytesIO(data))
    im = im.convert("L" if len(shape) == 2 else "RGB")
    if im.size != (shape[1], shape[0]):
        im = im.resize((shape[1], shape[0]), Image.Resampling.BICUBIC)
    return np.asarray(im, dtype=np.uint8)


def code_images(pixels: np.ndarray, s: Setting) -> tuple[np.ndarray, np.ndarray, float]:
    """Code every image as its own file: (bytes per image, decoded images, encode seconds per image)."""
    sizes = np.empty(len(pixels), dtype=np.int64)
    out = np.empty_like(pixels)
    t_enc = 0.0
    for i, img in enumerate(pixels):
        t = time.perf_counter()
        data = encode(img, s)
        t_enc += time.perf_counter() - t
        sizes[i] = len(data)
        out[i] = decode(data, img.shape)
    return sizes, out, t_enc / max(len(pixels), 1)


def mean_sizes(x: np.ndarray, setts: Iterable[Setting]) -> dict[str, float]:
    """Mean encoded bytes per input of float inputs ``x`` for each setting (no task net needed)."""
    lay = layout(x)
    px = to_pixels(x, lay)
    return {s.label: float(np.mean([len(encode(img, s)) for img in px])) for s in setts}


# ---------------------------------------------------------------------------------------------- measure


def _stats(sizes: np.ndarray, acc: float, agree: float, enc_s: float) -> dict[str, Any]:
    return {"mean_bytes": float(sizes.mean()), "median_bytes": float(np.median(sizes)), "min_bytes": int(sizes.min()),
            "max_bytes": int(sizes.max()), "accuracy": acc, "agreement_with_f": agree, "encode_ms": 1e3 * enc_s,
            "n": len(sizes)}


def measure(model, splits: dict[str, Any], setts: Sequence[Setting], *, batch_size: int = 500,
            known: dict[str, dict[str, Any]] | None = None, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """f's accuracy on every split (name -> ArraySplit) uncoded, and after each setting; bytes per input.

    ``known`` maps setting labels to rows measured before on the same inputs and task net (see
    :func:`stored_rows`); those settings are not coded again.
    """
    import torch

    from tasknet_edge.models.store import accuracy, predict_logits

    def scores(x: np.ndarray, y: np.ndarray, ref: torch.Tensor | None) -> tuple[float, float, torch.Tensor]:
        """(accuracy on the labels, agreement with f's predictions ``ref`` on the raw input, predictions)."""
        logits = predict_logits(model, x, batch_size)
        return accuracy(logits, y), (1.0 if ref is None else accuracy(logits, ref)), logits.argmax(1)

    lays = {n: layout(sp.x) for n, sp in splits.items()}
    px = {n: to_pixels(sp.x, lays[n]) for n, sp in splits.items()}
    raw: dict[str, Any] = {}
    ref: dict[str, torch.Tensor] = {}
    for n, sp in splits.items():
        acc, _, ref[n] = scores(sp.x, sp.y, None)
        # the 8-bit image itself (what a lossless format must reproduce), next to the float input
        acc8, agree8, _ = scores(from_pixels(px[n], lays[n]), sp.y, ref[n])
        raw[n] = {"accuracy": acc, "accuracy_8bit": acc8, "agreement_8bit": agree8, "bytes": int(px[n][0].size),
                  "n": len(sp)}
    rows = []
    known = known or {}
    for k, s in enumerate(setts):
        if s.label in known:
            rows.append(known[s.label])
            continue
        row: dict[str, Any] = {"format": s.fmt, "quality": s.quality, "scale": s.scale, "label": s.label}
        for n, sp in splits.items():
            sizes, dec, enc_s = code_images(px[n], s)
            acc, agree, _ = scores(from_pixels(dec, lays[n]), sp.y, ref[n])
            row[n] = _stats(sizes, acc, agree, enc_s)
        rows.append(row)
        if log:
            log(f"  [{k + 1}/{len(setts)}] {s.label}: " + ", ".join(
                f"{n} {row[n]['mean_bytes']:.1f} B {100 * row[n]['accuracy']:.2f}%" for n in splits))
    first = next(iter(lays.values()))
    return {"uncompressed": raw, "rows": rows,
            "pixels": {"scale": first.scale, "grey": first.grey, "exact_8bit": all(v.exact for v in lays.values()),
                       "shape": list(next(iter(px.values())).shape[1:])}}


MEASURE_VERSION = 1  # bump when what measure() computes for a setting changes


def measure_key(data_sha256: str, task_sha256: str, limit: int | None) -> dict[str, Any]:
    """What a setting's measured row depends on besides the setting: the data, the task net and the slice."""
    return {"version": MEASURE_VERSION, "data": data_sha256, "task_model": task_sha256, "limit": limit}


def stored_rows(path: str | Path, key: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The rows (by setting label) of the codecs.json at ``path`` if it was measured under ``key``, else {}:
    a later run (a sweep added, more qualities) then codes only the settings it has not seen (minutes each)."""
    import json

    try:
        old = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    old_key = old.get("measure_key") if isinstance(old, dict) else None
    if not isinstance(old_key, dict) or any(old_key.get(k) != v for k, v in key.items()):
        return {}
    return {r["label"]: r for r in old.get("rows", []) if isinstance(r, dict) and "label" in r}


# ------------------------------------------------------------------------------------------ learned points


def fixed_length_points(sweep_dir: Path, recipe: str, limit: int | None = None) -> list[dict[str, Any]]:
    """tasknet's int8 / categorical messages and the task-agnostic VAE: Z bytes per message, every message;
    the accuracies each run recorded on its whole splits (``limit`` does not apply: nothing is re-measured)."""
    from tasknet_edge.bench.sweeps import load_sweep

    out = []
    for e in load_sweep(sweep_dir, recipe):
        if e["z"] is None or e.get("payload_bytes") is None or e["test_accuracy"] is None:
            continue  # the uncompressed reference, or a regression point
        family = ("task-agnostic VAE (int8)" if e["scheme"] == "task-agnostic"
                  else f"{e['scheme']} {msg.kind(e.get('message') or msg.SCALAR.name).label}")
        b = float(e["payload_bytes"])
        out.append({"family": family, "label": f"Z={e['z']}" + (f" cut {e['cut']}" if e.get("cut") else ""),
                    "scheme": e["scheme"], "z": e["z"], "cut": e.get("cut"), "message": e.get("message"),
                    "valid_bytes": b, "test_bytes": b, "valid_accuracy": e.get("valid_accuracy"),
                    "test_accuracy": float(e["test_accuracy"]), "source": e["path"]})
    return out


ENTROPY_FRAME = 256  # messages per range-coded block frame (the link's largest; the bench's headline size)


def entropy_points(sweep_dir: Path, recipe: str, limit: int | None = None) -> list[dict[str, Any]]:
    """tasknet's and task-aware's points as the link sends them entropy-coded: range-coded block frames of
    ``ENTROPY_FRAME`` messages under each point's prior, bytes per message counted from the frames (headers
    included) and every frame decoded back (:func:`tasknet_edge.bench.wire_bytes.measure_point`), on the first
    ``limit`` inputs of each split (the codecs' slice; None: all)."""
    from tasknet_edge.bench.sweeps import load_sweep

    from .wire_bytes import measure_point

    out = []
    seen: dict[str, dict[str, float]] = {}  # f's own accuracy, measured once per task model
    for e in load_sweep(sweep_dir, recipe):
        run_dir = Path(sweep_dir) / Path(e["path"]).parent
        if e["z"] is None or e["scheme"] not in ("tasknet", "task-aware") or e["test_accuracy"] is None \
                or not (run_dir / "codec.pt").is_file():  # a metrics record without a trained codec: nothing to code
            continue
        m = measure_point(run_dir, [ENTROPY_FRAME], uncompressed=seen, limit=limit)
        v, t = m["splits"]["valid"], m["splits"]["test"]
        key = str(ENTROPY_FRAME)
        out.append({"family": f"{e['scheme']} entropy-coded", "scheme": e["scheme"], "z": e["z"], "cut": e.get("cut"),
                    "label": f"Z={e['z']}" + (f" cut {e['cut']}" if e.get("cut") else ""), "message": "entropy",
                    "valid_bytes": v["bytes_per_message"]["entropy"][key],
                    "test_bytes": t["bytes_per_message"]["entropy"][key], "valid_accuracy": v["accuracy"],
                    "test_accuracy": t["accuracy"], "frame_messages": ENTROPY_FRAME, "source": e["path"]})
    return out


PointSource = Callable[[Path, str, "int | None"], list[dict[str, Any]]]
# Where learned points come from: each source reads a sweep directory and returns points with family, label,
# valid/test bytes per message and valid/test accuracy (measured on the first ``limit`` inputs of each split
# where the source measures anything).
POINT_SOURCES: list[PointSource] = [fixed_length_points, entropy_points]


def learned_points(sweep_dir: str | Path, recipe: str, sources: Sequence[PointSource] | None = None,
                   limit: int | None = None) -> list[dict]:
    """Every point the sources find in ``sweep_dir`` (a sweep of ``recipe``); what a source measures, it
    measures on the first ``limit`` inputs of each split (the slice ``bench codecs --limit`` codes)."""
    pts = [p for src in (POINT_SOURCES if sources is None else sources) for p in src(Path(sweep_dir), recipe, limit)]
    return sorted(pts, key=lambda p: (p["family"], p["test_bytes"], p["label"]))


def classical_points(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The measured settings in the same point form as the learned ones."""
    side = result["pixels"]["shape"][1]
    return [{"family": FORMATS[r["format"]].display + ("" if r["scale"] == 1 else f" at {round(side * r['scale'])} px"),
             "label": r["label"], "valid_bytes": r["valid"]["mean_bytes"], "test_bytes": r["test"]["mean_bytes"],
             "valid_accuracy": r["valid"]["accuracy"], "test_accuracy": r["test"]["accuracy"]}
            for r in result["rows"]]


# ------------------------------------------------------------------------------------------------ choices


def smallest_at(points: Sequence[dict[str, Any]], accuracy: float) -> dict[str, Any] | None:
    """The point with the fewest validation bytes whose validation accuracy reaches ``accuracy``."""
    ok = [p for p in points if p.get("valid_accuracy") is not None and p["valid_accuracy"] >= accuracy - 1e-12]
    return min(ok, key=lambda p: (p["valid_bytes"], -p["valid_accuracy"])) if ok else None


def _ratio(classical: dict | None, learned: dict | None, header: int) -> dict[str, Any] | None:
    if not classical or not learned:
        return None
    return {"classical": classical["label"], "classical_test_bytes": classical["test_bytes"],
            "classical_test_accuracy": classical["test_accuracy"], "learned": learned["label"],
            "learned_test_bytes": learned["test_bytes"], "learned_test_accuracy": learned["test_accuracy"],
            "ratio_payload": classical["test_bytes"] / learned["test_bytes"],
            "ratio_framed": (classical["test_bytes"] + header) / (learned["test_bytes"] + header)}


def headline(result: dict[str, Any], learned: Sequence[dict[str, Any]], *, tolerance: float = TOLERANCE,
             scheme: str = "tasknet", header_bytes: int | None = None) -> dict[str, Any]:
    """The headline comparison, every choice made on the validation split.

    tasknet's point: its smallest message within ``tolerance`` of uncompressed validation accuracy.  It is
    compared with (a) the smallest classical code within the same tolerance and (b) the smallest classical
    code at least as accurate as that point.  Ratios are classical / tasknet test bytes, for the payload
    alone and with ``header_bytes`` of framing added to both (default: the link's single-message frame header,
    :data:`tasknet_edge.link.frame.HEADER_BYTES`).
    """
    if header_bytes is None:
        from tasknet_edge.link.frame import HEADER_BYTES as header_bytes
    classical = classical_points(result)
    target = result["uncompressed"]["valid"]["accuracy"] - tolerance
    # one message per frame, as a robot that cannot wait sends it; entropy-coded blocks are listed in matches
    ours = [p for p in learned if p.get("scheme") == scheme and p.get("message") != "entropy"]
    tn = smallest_at(ours, target)
    c_tol = smallest_at(classical, target)
    c_match = smallest_at(classical, tn["valid_accuracy"]) if tn else None
    matches = []
    for p in learned:
        if p.get("valid_accuracy") is None:
            continue
        c = smallest_at(classical, p["valid_accuracy"])
        matches.append({"family": p["family"], "label": p["label"], "valid_accuracy": p["valid_accuracy"],
                        "test_accuracy": p["test_accuracy"], "test_bytes": p["test_bytes"],
                        "classical": c["label"] if c else None,
                        "classical_test_bytes": c["test_bytes"] if c else None,
                        "classical_test_accuracy": c["test_accuracy"] if c else None,
                        "ratio_payload": c["test_bytes"] / p["test_bytes"] if c else None})
    return {"tolerance": tolerance, "target_valid_accuracy": target, "header_bytes": header_bytes,
            "learned_points": len(learned),
            "scheme": scheme, "learned_point": tn, "smallest_classical_within_tolerance": c_tol,
            "vs_within_tolerance": _ratio(c_tol, tn, header_bytes),
            "vs_same_accuracy": _ratio(c_match, tn, header_bytes),
            "learned_without_valid_accuracy": [p["label"] for p in learned if p.get("valid_accuracy") is None],
            "matches": matches}


# ------------------------------------------------------------------------------------------------ outputs

CSV_COLUMNS = ("family", "label", "format", "quality", "scale", "valid_mean_bytes", "test_mean_bytes",
               "test_median_bytes", "test_max_bytes", "valid_accuracy", "test_accuracy", "test_agreement_with_f",
               "encode_ms")


def csv_rows(result: dict[str, Any], learned: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per point: the uncoded input, each classical setting, each learned point."""
    unc = result["uncompressed"]
    rows = [{"family": "uncompressed", "label": "raw 8-bit", "valid_mean_bytes": unc["valid"]["bytes"],
             "test_mean_bytes": unc["test"]["bytes"], "valid_accuracy": unc["valid"]["accuracy"],
             "test_accuracy": unc["test"]["accuracy"]}]
    for p, r in zip(classical_points(result), result["rows"], strict=True):
        t = r["test"]
        rows.append({"family": p["family"], "label": r["label"], "format": r["format"], "quality": r["quality"],
                     "scale": r["scale"], "valid_mean_bytes": r["valid"]["mean_bytes"],
                     "test_mean_bytes": t["mean_bytes"], "test_median_bytes": t["median_bytes"],
                     "test_max_bytes": t["max_bytes"], "valid_accuracy": r["valid"]["accuracy"],
                     "test_accuracy": t["accuracy"], "test_agreement_with_f": t["agreement_with_f"],
                     "encode_ms": t["encode_ms"]})
    rows += [{"family": p["family"], "label": p["label"], "valid_mean_bytes": p["valid_bytes"],
              "test_mean_bytes": p["test_bytes"], "test_median_bytes": p["test_bytes"],
              "test_max_bytes": p["test_bytes"], "valid_accuracy": p["valid_accuracy"],
              "test_accuracy": p["test_accuracy"]} for p in learned]
    return rows


def to_csv(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k) for k in CSV_COLUMNS})
    return buf.getvalue()


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def _b(v: float | None) -> str:
    return "-" if v is None else (f"{v:.0f}" if v >= 100 or float(v).is_integer() else f"{v:.1f}")


def format_table(rows: Sequence[dict[str, Any]], head: dict[str, Any], recipe: str) -> str:
    """A readable table of every point, then the headline lines."""
    heads = ("family", "setting", "valid B", "test B", "median", "max", "valid acc", "test acc", "encode ms")
    lines = [(r["family"], r["label"], _b(r.get("valid_mean_bytes")), _b(r.get("test_mean_bytes")),
              _b(r.get("test_median_bytes")), _b(r.get("test_max_bytes")), _pct(r.get("valid_accuracy")),
              _pct(r.get("test_accuracy")), "-" if r.get("encode_ms") is None else f"{r['encode_ms']:.2f}")
             for r in rows]
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(heads)]
    fmt = "  ".join(f"{{:<{w}}}" if i < 2 else f"{{:>{w}}}" for i, w in enumerate(widths))
    out = [fmt.format(*heads), fmt.format(*("-" * w for w in widths))] + [fmt.format(*line) for line in lines]
    out.append("")
    out += headline_lines(head, recipe)
    return "\n".join(out)


def headline_lines(head: dict[str, Any], recipe: str) -> list[str]:
    """The headline in words (test figures; every choice made on the validation split)."""
    tol = f"{100 * head['tolerance']:g} pp"
    c = head["smallest_classical_within_tolerance"]
    lines = [f"{recipe}: smallest classical code within {tol} of uncompressed (chosen on valid): "
             + (f"{c['label']}, {_b(c['test_bytes'])} B, {_pct(c['test_accuracy'])} test" if c else "none")]
    tn = head["learned_point"]
    if tn is None:
        lines.append(f"{recipe}: no {head['scheme']} point within {tol} on the validation split" if
                     head.get("learned_points") else f"{recipe}: no learned points (give --codecs SWEEP_DIR)")
    else:
        lines.append(f"{recipe}: {head['scheme']}'s smallest within {tol} (chosen on valid): {tn['label']} "
                     f"({tn['family']}): {_b(tn['test_bytes'])} B, {_pct(tn['test_accuracy'])} test")
    for key, what in (("vs_within_tolerance", f"the smallest classical code within {tol}"),
                      ("vs_same_accuracy", "the smallest classical code at least as accurate on valid")):
        r = head[key]
        if tn is not None:
            lines.append(f"  vs {what}: " + (
                f"{r['classical']} {_b(r['classical_test_bytes'])} B ({_pct(r['classical_test_accuracy'])}): "
                f"{r['ratio_payload']:.1f}x fewer bytes ({r['ratio_framed']:.1f}x with {head['header_bytes']} B "
                f"of framing on each)" if r else "no classical setting reaches it"))
    if head["matches"]:
        lines.append(f"{recipe}: each learned point vs the smallest classical code at least as accurate on valid:")
    for m in head["matches"]:
        lines.append(f"  {m['family']} {m['label']}: {_b(m['test_bytes'])} B, {_pct(m['test_accuracy'])}; " + (
            f"{m['classical']} {_b(m['classical_test_bytes'])} B ({_pct(m['classical_test_accuracy'])}), "
            f"{m['ratio_payload']:.1f}x" if m["classical"] else "no classical setting reaches it"))
    return lines


FAMILY_STYLE = {"JPEG": ("tab:blue", "s"), "WebP": ("tab:purple", "D"), "PNG": ("tab:gray", "P"),
                "tasknet int8": ("tab:orange", "o"), "tasknet categorical": ("tab:red", "*"),
                "tasknet entropy-coded": ("tab:olive", "X"), "task-aware entropy-coded": ("tab:cyan", "X"),
                "task-agnostic VAE (int8)": ("tab:brown", "v")}


def plot(path: str | Path, result: dict[str, Any], learned: Sequence[dict[str, Any]], head: dict[str, Any],
         title: str) -> Path:
    """Test accuracy against bytes per message (log x): classical curves, learned points, uncompressed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    groups: dict[str, list[dict[str, Any]]] = {}
    for p in [*classical_points(result), *learned]:
        groups.setdefault(p["family"], []).append(p)
    unc = result["uncompressed"]["test"]
    tol = head["tolerance"]
    for ax in axes:
        for fam, ps in groups.items():
            ps = sorted(ps, key=lambda p: p["test_bytes"])
            color, marker = FAMILY_STYLE.get(fam.split(" at ")[0], (None, "o"))
            ax.plot([p["test_bytes"] for p in ps], [100 * p["test_accuracy"] for p in ps],
                    ls="--" if " at " in fam else "-", marker=marker, color=color, label=fam, ms=6)
        ax.axhline(100 * unc["accuracy"], color="tab:green", ls="--", lw=1, label="uncompressed input")
        ax.axhline(100 * (unc["accuracy"] - tol), color="tab:green", ls=":", lw=1,
                   label=f"uncompressed - {100 * tol:g} pp")
        ax.axvline(unc["bytes"], color="k", ls=":", lw=1, label=f"raw 8-bit input ({unc['bytes']} B)")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("bytes per message (one file or payload per input, no framing; entropy-coded: "
                      f"blocks of {ENTROPY_FRAME}, frame headers included)")
        ax.grid(alpha=0.3, which="both")
    for key in ("vs_within_tolerance", "vs_same_accuracy"):
        r = head.get(key)
        if r:
            axes[1].annotate(f"{r['ratio_payload']:.0f}x tasknet's bytes",
                             (r["classical_test_bytes"], 100 * r["classical_test_accuracy"]),
                             textcoords="offset points", xytext=(6, -12), fontsize=8)
    axes[0].set_ylabel("test accuracy of f (%)")
    fig.suptitle(title)
    axes[0].set_title("all points")
    axes[0].legend(fontsize=7, loc="lower right")
    axes[1].set_ylim(100 * (unc["accuracy"] - 5 * max(tol, 0.002)), 100.2)
    axes[1].set_title(f"near uncompressed (to {100 * unc['accuracy']:.2f}% - {500 * max(tol, 0.002):g} pp)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)


def resize_inputs(x: np.ndarray, hw: Sequence[int]) -> np.ndarray:
    """Float inputs resampled (bicubic, on their 8-bit images) to height x width ``hw``."""
    from PIL import Image

    lay = layout(x)
    px = to_pixels(x, lay)
    h, w = int(hw[0]), int(hw[1])
    out = np.stack([np.asarray(Image.fromarray(p).resize((w, h), Image.Resampling.BICUBIC)) for p in px])
    return from_pixels(out, lay)
