"""The bug-planting and mutation benchmarks stay pointed at real code: every plant applies to today's tree
exactly once, and every mutation target names files and a nested function that exist."""

from __future__ import annotations

from pathlib import Path

import pytest
from tasknet_edge.benchmarks.mutation import TARGETS, _changed_lines, _natural, inner_lines
from tasknet_edge.benchmarks.plant_bugs import PLANTS, ROOT, apply, verdict

INSTALLED = {"tasknet_edge/cli/": "cli/", "tasknet_edge/export/": "export/", "tasknet_edge/benchmarks/": "benchmarks/"}


def _source(installed: str) -> str:
    """A path as installed (tasknet_edge/export/x.py) -> the path in the repository (export/x.py)."""
    for prefix, folder in INSTALLED.items():
        if installed.startswith(prefix):
            return folder + installed[len(prefix):]
    return installed


@pytest.mark.parametrize("plant", PLANTS, ids=[p.name for p in PLANTS])
def test_each_plant_changes_its_file_once(plant, tmp_path):
    text = (ROOT / plant.path).read_text()
    assert text.count(plant.old) == 1 and plant.old != plant.new
    copy = tmp_path / plant.path
    copy.parent.mkdir(parents=True)
    copy.write_text(text)
    apply(tmp_path, plant)
    assert copy.read_text().count(plant.new) == 1
    if plant.old not in plant.new:
        with pytest.raises(RuntimeError, match="occurs 0 times"):
            apply(tmp_path, plant)  # the text is gone: planting twice is refused
    assert all(Path(ROOT, t.split("::")[0]).exists() for t in plant.tests if t.startswith("tests/"))


def test_plant_verdicts():
    assert verdict({"exit_code": 1}, None) == "caught" and verdict({"exit_code": 0}, None) == "missed"
    assert verdict({"exit_code": 2}, None) == "error" and verdict({"exit_code": 1}, {"exit_code": 1}) == "control-failed"
    assert [p.item for p in PLANTS] == [1, 2, 3, 4, 5, 6, 7]


def test_mutation_targets_name_what_exists():
    for t in TARGETS:
        assert all((ROOT / _source(f)).is_file() for f in t.files), t.name
    floor = next(t for t in TARGETS if t.inner)
    lines = inner_lines(ROOT, "tasknet_edge/train/sweep.py", *floor.inner)
    assert "def floor_for(i: int) -> float | None:" in lines and "prev = [chosen_valid_accuracy(done[j]) for j, q in " \
        "enumerate(plan)" in lines
    assert _changed_lines("--- a\n+++ b\n-    x = 1\n+    x = 2\n") == ["x = 1"]
    assert sorted(["m.x_f__mutmut_10", "m.x_f__mutmut_9", "m.x_e__mutmut_2"], key=_natural) == [
        "m.x_e__mutmut_2", "m.x_f__mutmut_9", "m.x_f__mutmut_10"]
