"""README figures come from benchmark records: the table is rebuilt from them, nothing else."""

from __future__ import annotations

import json

import pytest

from tasknet_edge.bench import figures


def test_record_and_readme_table(tmp_path):
    d = tmp_path / "figs"
    figures.record("b1", "python -m x --y", [("speed", "3.0x"), ("size", "12 B")], out_dir=d)
    rec = json.loads((d / "b1.json").read_text())
    assert rec["command"] == "python -m x --y" and rec["rows"][1] == {"what": "size", "figure": "12 B"}
    assert rec["machine"].startswith(f"{__import__('os').cpu_count()} cores") and "torch" in rec["versions"]
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{figures.BEGIN}\nstale | row\n{figures.END}\noutro\n")
    assert figures.update_readme(readme, d)
    text = readme.read_text()
    assert "stale" not in text and "| speed | 3.0x | `python -m x --y` |" in text
    assert text.startswith("intro\n") and text.endswith("outro\n")
    assert not figures.update_readme(readme, d)  # idempotent


def test_readme_without_markers_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("no block here\n")
    with pytest.raises(ValueError, match="no figures block"):
        figures.update_readme(readme, tmp_path)


def test_the_repository_readme_is_up_to_date_with_its_records():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    text = (root / "README.md").read_text()
    block = text.split(figures.BEGIN, 1)[1].split(figures.END, 1)[0].strip()
    assert block == figures.table(root / "docs" / "figures"), "run 'make figures'"
