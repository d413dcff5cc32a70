"""Figures with their provenance: a benchmark records what it measured, with the command that measured
it, the date and the machine; the figures tables (README's headline rows, docs/benchmarks.md's every row)
and the PNGs under docs/ are generated from these records (``make figures``), so every number has one source.

A record is ``<dir>/<benchmark>.json``: ``{"benchmark", "command", "measured", "machine", "versions",
"rows": [{"what", "figure"}, ...]}``, optionally ``"plot"``: ``{"file": "docs/NAME.png", "title", "xlabel",
"ylabel", "series": [{"label", "marker", "line", "annotate", "points": [[x, y, label], ...]}], "hlines": [{"y", "label"}],
"vlines": [{"x", "label"}]}``.  The default directory is ``docs/figures`` of the working directory
(benchmarks run from the repository root).
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path
from typing import Any

from tasknet_edge.store.artifacts import atomic_path, read_json, versions, write_json, write_text

DEFAULT_DIR = Path("docs") / "figures"
# The README's rows: (benchmark, start of the row's "what"); a rerun of the benchmark keeps them.
HEADLINES = (
    ("mnist_sweep", "MNIST tasknet Z=3 (lambda 0.01)"), ("mnist_sweep", "MNIST tasknet Z=1 (one categorical byte)"),
    ("mnist_sweep", "MNIST task-agnostic VAE Z=8"), ("mnist_seeds", "MNIST tasknet Z=3 per seed"),
    ("codecs_bench", "mnist codecs (23 settings): tasknet Z=1 (1 B, 98.61%) vs that code"),
    ("codecs_bench", "terrain codecs (23 settings): task-aware Z=128 cut 6c (128 B, 94.00%) vs that code"),
    ("entropy_bench", "MNIST entropy-coded, chosen on valid"),
    ("terrain_targets", "terrain (terrain, synthetic): 5c, Z=16"),
    ("terrain_targets", "terrain (terrain, synthetic): cuts 4c+ at Z=128"),
    ("export_bench", "deployed int8 pair vs PyTorch float"),
    ("golden_agreement", "emulated Edge TPU check vs the real edgetpu_compiler"),
    ("recipe_sensors", "sensors (SYNTHETIC): tasknet / task-agnostic Z=2"),
    ("recipe_fashion", "Fashion-MNIST: tasknet / task-agnostic Z=3"),
    ("plan_bench", "mnist plan vs an exhaustive sweep"),
)
BEGIN, END = "<!-- figures:begin (make figures) -->", "<!-- figures:end -->"


def machine() -> str:
    """A short description of this machine: cores, CPU model, native bf16 or not."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        bf16 = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
        model += ", native bf16" if bf16 else ", no native bf16"
    except (ImportError, AttributeError):
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{os.cpu_count()} cores, {model}, load {load:.1f} at the end"


def record(benchmark: str, command: str, rows: list[tuple[str, str]], *, out_dir: str | os.PathLike | None = None,
           extra: dict[str, Any] | None = None, measured: tuple[str, str] | None = None) -> Path:
    """Write the figures of one benchmark run (replacing that benchmark's earlier record).  ``measured``:
    (date, machine) of a run recorded again from its files, which were measured then, not now."""
    d = Path(out_dir) if out_dir is not None else DEFAULT_DIR
    d.mkdir(parents=True, exist_ok=True)
    date, where = measured or (_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d"), machine())
    rec = {"benchmark": benchmark, "command": command, "measured": date, "machine": where,
           "versions": versions(), "rows": [{"what": w, "figure": f} for w, f in rows], **(extra or {})}
    return write_json(d / f"{benchmark}.json", rec)


def records(records_dir: str | os.PathLike = DEFAULT_DIR) -> list[dict[str, Any]]:
    return [read_json(p, "figures record") for p in sorted(Path(records_dir).glob("*.json"))]


def table(records_dir: str | os.PathLike = DEFAULT_DIR) -> str:
    """The full figures table (Markdown) from every record in ``records_dir``, benchmark by name."""
    lines = ["| what | figure | command | measured |", "|---|---|---|---|"]
    for r in records(records_dir):
        for row in r["rows"]:
            lines.append(f"| {row['what']} | {row['figure']} | `{r['command']}` | {r['measured']}, {r['machine']} |")
    return "\n".join(lines)


def headline_table(records_dir: str | os.PathLike = DEFAULT_DIR, headlines=HEADLINES) -> str:
    """The README's short table: the ``headlines`` rows that a record holds, with the record's name."""
    lines = ["| what | figure | record |", "|---|---|---|"]
    for r in records(records_dir):
        for row in r["rows"]:
            if any(r["benchmark"] == b and row["what"].startswith(w) for b, w in headlines):
                lines.append(f"| {row['what']} | {row['figure']} | `{r['benchmark']}` |")
    return "\n".join(lines)


def update_block(path: str | os.PathLike, block: str) -> bool:
    """Replace the block between the figure markers of the file at ``path``; True if it changed."""
    path = Path(path)
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise ValueError(f"{path} has no figures block ({BEGIN} ... {END})")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{BEGIN}\n{block}\n{END}{tail}"
    if new != text:
        write_text(path, new)
    return new != text


def update_readme(readme: str | os.PathLike = "README.md", records_dir: str | os.PathLike = DEFAULT_DIR) -> bool:
    """Replace the figures block of ``readme`` with :func:`headline_table`; True if it changed."""
    return update_block(readme, headline_table(records_dir))


def plot_path(rec: dict[str, Any], root: Path) -> Path:
    """Where a record's plot goes: a .png under ``root``/docs (a record names no other file)."""
    rel = Path(str(rec["plot"]["file"]))
    if rel.is_absolute() or ".." in rel.parts or rel.parts[:1] != ("docs",) or rel.suffix != ".png":
        raise ValueError(f"record {rec.get('benchmark')!r}: plot file {str(rel)!r} is not a .png under docs/")
    return root / rel


def draw(spec: dict[str, Any], path: Path) -> Path:
    """A record's plot: accuracy (y) against bytes (x, log), a series per family, labelled points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for s in spec["series"]:
        xs, ys = [p[0] for p in s["points"]], [p[1] for p in s["points"]]
        ax.plot(xs, ys, marker=s.get("marker", "o"), ls="-" if s.get("line") else "none", label=s["label"])
        for p in s["points"] if s.get("annotate") else ():
            ax.annotate(str(p[2]), (p[0], p[1]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    for h in spec.get("hlines", []):
        ax.axhline(h["y"], ls="--", c="k", lw=1, label=h["label"])
    for v in spec.get("vlines", []):
        ax.axvline(v["x"], ls=":", c="r", lw=1, label=v["label"])
    ax.set_xscale("log")
    ax.set_title(spec.get("title", ""), fontsize=10)
    ax.set_xlabel(spec["xlabel"])
    ax.set_ylabel(spec["ylabel"])
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png", metadata={"Software": None})
    plt.close(fig)
    return path


def regenerate(root: str | os.PathLike = ".", records_dir: str | os.PathLike | None = None) -> list[Path]:
    """Every generated file of ``root``: README's and docs/benchmarks.md's tables, each record's plot, and
    the synthetic terrain's contact sheet (a pure function of the generator).  Returns what changed."""
    from tasknet_edge.data.terrain import contact_sheet

    root = Path(root)
    d = Path(records_dir) if records_dir is not None else root / DEFAULT_DIR
    changed = [p for p, block in ((root / "README.md", headline_table(d)), (root / "docs" / "benchmarks.md", table(d)))
               if update_block(p, block)]
    for rec in records(d):
        if "plot" in rec:
            changed.append(draw(rec["plot"], plot_path(rec, root)))
    changed.append(contact_sheet(root / "docs" / "terrain_contact_sheet.png"))
    return changed


def main() -> None:
    """``python -m tasknet_edge.bench.figures``: regenerate the figures tables and PNGs from the records."""
    for path in regenerate():
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
