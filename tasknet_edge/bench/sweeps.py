"""A trained codec sweep read back for the benches: one entry per point's metrics.json."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tasknet_edge.errors import UserError
from tasknet_edge.split.cut import canonical_cut
from tasknet_edge.store.records import chosen_valid_accuracy, read_metrics


def load_sweep(sweep_dir: str | Path, recipe: str | None = None) -> list[dict[str, Any]]:
    """The ``metrics.json`` files of a codec sweep (recipe, scheme, z, lam, cut, test_accuracy, payload_bytes,
    message and the validation accuracy the point was kept by, each)."""
    d = Path(sweep_dir)
    if not d.is_dir():
        raise UserError(f"codec sweep directory {str(d)!r} does not exist")
    files = sorted(d.rglob("metrics.json"))
    if not files:
        raise UserError(f"no metrics.json under {str(d)!r}; give the output directory of a codec sweep")
    out = []
    for f in files:
        m = read_metrics(f, strict=False)  # every field present has its type
        missing = [k for k in ("recipe", "z", "cut", "test_accuracy") if not isinstance(m, dict) or k not in m]
        if missing:
            raise UserError(f"{str(f)!r} lacks {', '.join(missing)}; is it a codec sweep's metrics.json?")
        out.append({"recipe": m["recipe"], "scheme": m.get("scheme"), "z": m["z"], "lam": m.get("lam"),
                    "cut": canonical_cut(str(m["cut"])) if m["cut"] is not None else None,
                    "test_accuracy": m["test_accuracy"], "path": str(f.relative_to(d)),
                    "payload_bytes": m.get("payload_bytes"), "message": m.get("message"),
                    "valid_accuracy": chosen_valid_accuracy(m)})
    if recipe is not None:
        others = sorted({str(e["recipe"]) for e in out} - {recipe})
        if others:
            raise UserError(f"codec sweep {str(d)!r} holds results of recipe {', '.join(others)}, not {recipe!r}; "
                            f"give a sweep of {recipe!r}")
    return out


def best_accuracy(entries: list[dict[str, Any]], cut: str, z: int) -> dict[str, Any] | None:
    """The highest test accuracy among sweep entries at this cut and Z (None when there is none)."""
    match = [e for e in entries if e["cut"] == cut and e["z"] is not None and int(e["z"]) == int(z)
             and e["test_accuracy"] is not None]
    return max(match, key=lambda e: float(e["test_accuracy"])) if match else None
