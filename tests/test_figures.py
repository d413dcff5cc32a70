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
    again = figures.record("b0", "python -m x", [], out_dir=d, measured=("2026-01-02", "2 cores, then"))
    assert json.loads(again.read_text())["measured"] == "2026-01-02"  # recorded again from a run's files
    assert json.loads(again.read_text())["machine"] == "2 cores, then"
    again.unlink()
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{figures.BEGIN}\nstale | row\n{figures.END}\noutro\n")
    assert figures.update_block(readme, figures.headline_table(d, headlines=[("b1", "speed")]))
    text = readme.read_text()
    assert "stale" not in text and "| speed | 3.0x | `b1` |" in text and "12 B" not in text  # headline rows only
    assert text.startswith("intro\n") and text.endswith("outro\n")
    assert not figures.update_block(readme, figures.headline_table(d, headlines=[("b1", "speed")]))  # idempotent
    full = tmp_path / "benchmarks.md"
    full.write_text(f"{figures.BEGIN}\n{figures.END}\n")
    assert figures.update_block(full, figures.table(d))
    assert "| size | 12 B | `python -m x --y` |" in full.read_text()


def test_readme_without_markers_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("no block here\n")
    with pytest.raises(ValueError, match="no figures block"):
        figures.update_readme(readme, tmp_path)


def test_the_repository_readme_is_up_to_date_with_its_records():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    d = root / "docs" / "figures"

    def block(path: Path) -> str:
        return path.read_text().split(figures.BEGIN, 1)[1].split(figures.END, 1)[0].strip()

    assert block(root / "README.md") == figures.headline_table(d), "run 'make figures'"
    assert block(root / "docs" / "benchmarks.md") == figures.table(d), "run 'make figures'"
    assert figures.headline_table(d).count("\n") == len(figures.HEADLINES) + 1  # every headline row is recorded
    plotted = [figures.plot_path(r, root) for r in figures.records(d) if "plot" in r]
    assert plotted and all(p.exists() for p in plotted)


def test_a_records_plot_is_drawn_where_it_says_and_only_under_docs(tmp_path):
    rec = {"benchmark": "b", "plot": {"file": "docs/b.png", "xlabel": "bytes", "ylabel": "accuracy (%)",
                                      "series": [{"label": "s", "points": [[1, 90.0, "Z=1"], [10, 95.0]]}],
                                      "hlines": [{"y": 96.0, "label": "f"}]}}
    path = figures.draw(rec["plot"], figures.plot_path(rec, tmp_path))
    assert path == tmp_path / "docs" / "b.png" and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for bad in ("../b.png", "/tmp/b.png", "docs/b.txt", "src/b.png"):
        with pytest.raises(ValueError, match="not a .png under docs"):
            figures.plot_path({"benchmark": "b", "plot": {"file": bad}}, tmp_path)


def test_the_entropy_bench_records_the_plot_make_figures_draws(tmp_path):
    from tasknet_edge.benchmarks.entropy_bench import plot_record

    def point(z, acc, int8, coded, rate=0.0):
        return {"recipe": "mnist", "scheme": "tasknet", "z": z, "rate_weight": rate,
                "uncompressed": {"test": 0.9922},
                "splits": {"test": {"accuracy": acc, "bytes_per_message": {"int8": {"256": int8},
                                                                          "entropy": {"256": coded}}}}}

    spec = plot_record([point(1, 0.9861, 1.024, 0.786), point(1, 0.9865, 1.024, 0.507, 1.0)], "256")
    assert spec["file"] == "docs/entropy_bench_mnist.png" and spec["series"][1]["points"][1][:2] == [0.507, 98.65]
    path = figures.draw(spec, figures.plot_path({"benchmark": "entropy_bench", "plot": spec}, tmp_path))
    assert path.stat().st_size > 1000


def test_the_codecs_bench_records_the_plot_make_figures_draws(tmp_path):
    from tasknet_edge.benchmarks.codecs_bench import plot_record

    def row(fmt, label, b, acc):
        return {"format": fmt, "scale": 1, "label": label, "valid": {"mean_bytes": b, "accuracy": acc},
                "test": {"mean_bytes": b, "accuracy": acc}}

    res = {"recipe": "mnist", "pixels": {"shape": [10, 28, 28]}, "uncompressed": {"test": {"accuracy": 0.9922}},
           "rows": [row("webp", "webp q1", 114.0, 0.9852), row("webp", "webp q5", 130.0, 0.9896),
                    row("png", "png", 274.0, 0.9922)],
           "learned": [{"family": "tasknet categorical", "label": "Z=1", "test_bytes": 1.0, "test_accuracy": 0.9861}]}
    spec = plot_record(res)
    by = {s["label"]: s for s in spec["series"]}
    assert spec["file"] == "docs/bench_codecs_mnist.png" and by["WebP"]["line"] and not by["PNG"]["line"]
    assert by["tasknet categorical"]["points"] == [[1.0, 98.61, "Z=1"]]
    assert figures.draw(spec, tmp_path / "c.png").stat().st_size > 1000


def test_every_figure_the_readme_and_docs_quote_is_in_a_record_they_cite():
    from pathlib import Path

    from tasknet_edge.bench import figures_audit

    missing, read = figures_audit.unmatched(Path(__file__).resolve().parents[1])
    assert read > 300, "the audit read almost no figures: its extraction broke"
    assert not missing, "figures in no record they cite (python -m tasknet_edge.bench.figures_audit):\n" + "\n".join(
        map(str, missing))


def test_the_audit_passes_a_recorded_figure_in_any_rounding_and_fails_an_invented_one(tmp_path, capsys):
    from tasknet_edge.bench import figures_audit

    (tmp_path / "docs" / "figures").mkdir(parents=True)
    figures.record("b1", "python -m x", [("speed", "113.8x fewer bytes")], out_dir=tmp_path / "docs" / "figures",
                   extra={"accuracy": 0.98123, "cost": 1.0449, "seconds": 235.2, "param_bytes": 307536})
    ok = ("# Page\n\nThe run (`docs/figures/b1.json`) reads 98.1% and 98.12%, costs 1.045 x the expert's, "
          "113.8x fewer bytes, 300.33KiB of parameters, 235 s.\n\n"
          "```sh\ntasknet train --limit 2000 --lam 0.01   # options are not figures\n```\n")
    (tmp_path / "README.md").write_text(ok)
    (tmp_path / "docs" / "a.md").write_text("# A\n\nNothing measured here, Z = 3 at 2026-12-18, torch 2.13.0.\n")
    assert figures_audit.unmatched(tmp_path) == ([], 6)
    assert figures_audit.main([str(tmp_path)]) == 0

    (tmp_path / "docs" / "a.md").write_text("# A\n\nPer `b1`, 97.2% and 1.046 (x), and 99.1% cited nowhere.\n\n"
                                            "## B\n\nIt took 12 s.\n")
    missing, _ = figures_audit.unmatched(tmp_path)
    assert [(f.line, f.text) for f in missing] == [(3, "97.2%"), (3, "1.046"), (3, "99.1%"), (7, "12 s")]
    assert figures_audit.main([str(tmp_path)]) == 1
    assert "docs/a.md:7: 12 s  (not in: no record cited in its paragraph or section)" in capsys.readouterr().out

    (tmp_path / "docs" / "figures" / "definitions.txt").write_text(
        "docs/a.md | It took 12 s | a setting, not a measurement\n")
    assert [f.text for f in figures_audit.unmatched(tmp_path)[0]] == ["97.2%", "1.046", "99.1%"]
    (tmp_path / "docs" / "figures" / "definitions.txt").write_text("docs/a.md | no reason given\n")
    assert figures_audit.main([str(tmp_path)]) == 2
    assert figures_audit.main([str(tmp_path / "docs")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "is not 'PAGE | PHRASE | REASON'" in err[0] and "no repository root" in err[1]


def test_the_audit_looks_for_a_figure_only_in_the_records_its_page_cites(tmp_path):
    from tasknet_edge.bench import figures_audit

    d = tmp_path / "docs" / "figures"
    figures.record("b1", "python -m b1", [("speed", "3.5 s")], out_dir=d)
    figures.record("b2", "python -m b2", [("size", "12 B")], out_dir=d)
    (tmp_path / "README.md").write_text("# R\n\nSee `b2`: 12 B in 3.5 s.\n\nSee `b1`: 3.5 s.\n\n```\n3.5 12\n```\n")
    (tmp_path / "docs" / "a.md").write_text("# A\n\nNone.\n")
    missing, read = figures_audit.unmatched(tmp_path)
    # the output block takes the records of the paragraph before it (b1): its 12 is b2's
    assert read == 5 and [(f.line, f.text) for f in missing] == [(3, "3.5 s"), (8, "12")]
