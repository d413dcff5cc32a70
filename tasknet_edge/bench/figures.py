"""Figures with their provenance: a benchmark records what it measured, with the command that measured
it, the date and the machine; the README's figures table is generated from these records
(``make figures``), so every number in it has one source.

A record is ``<dir>/<benchmark>.json``: ``{"benchmark", "command", "measured", "machine", "versions",
"rows": [{"what", "figure"}, ...]}``.  The default directory is ``docs/figures`` of the working directory
(benchmarks run from the repository root).
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path
from typing import Any

from tasknet_edge.store.artifacts import read_json, versions, write_json, write_text

DEFAULT_DIR = Path("docs") / "figures"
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
           extra: dict[str, Any] | None = None) -> Path:
    """Write the figures of one benchmark run (replacing that benchmark's earlier record)."""
    d = Path(out_dir) if out_dir is not None else DEFAULT_DIR
    d.mkdir(parents=True, exist_ok=True)
    rec = {"benchmark": benchmark, "command": command,
           "measured": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d"), "machine": machine(),
           "versions": versions(), "rows": [{"what": w, "figure": f} for w, f in rows], **(extra or {})}
    return write_json(d / f"{benchmark}.json", rec)


def table(records_dir: str | os.PathLike = DEFAULT_DIR) -> str:
    """The README's figures table (Markdown) from every record in ``records_dir``, benchmark by name."""
    recs = [read_json(p, "figures record") for p in sorted(Path(records_dir).glob("*.json"))]
    lines = ["| what | figure | command | measured |", "|---|---|---|---|"]
    for r in recs:
        for row in r["rows"]:
            lines.append(f"| {row['what']} | {row['figure']} | `{r['command']}` | {r['measured']}, {r['machine']} |")
    return "\n".join(lines)


def update_readme(readme: str | os.PathLike = "README.md", records_dir: str | os.PathLike = DEFAULT_DIR) -> bool:
    """Replace the block between the figure markers of ``readme`` with :func:`table`; True if it changed."""
    path = Path(readme)
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise ValueError(f"{path} has no figures block ({BEGIN} ... {END})")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{BEGIN}\n{table(records_dir)}\n{END}{tail}"
    if new != text:
        write_text(path, new)
    return new != text


def main() -> None:
    """``python -m tasknet_edge.bench.figures``: regenerate the README's figures table."""
    changed = update_readme()
    print(f"README.md figures table {'updated' if changed else 'unchanged'} from {DEFAULT_DIR}/")


if __name__ == "__main__":
    main()
