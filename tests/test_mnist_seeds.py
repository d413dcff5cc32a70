"""The seed benchmark's judge and scheduler (the long runs themselves are the benchmark)."""

from pathlib import Path

from tasknet_edge.benchmarks.mnist_seeds import Task, check_targets, plan, run_tasks


def _rows(gaps3, gaps1, unc=0.99):
    return [{"seed": k, "uncompressed": unc, "z3": unc - g3 / 100, "z1": unc - g1 / 100}
            for k, (g3, g1) in enumerate(zip(gaps3, gaps1, strict=True))]


def test_worst_seed_decides_and_goals_are_separate():
    checks = {n: ok for n, ok, _ in check_targets(_rows([0.4, 0.6, 0.9], [1.0, 1.4, 0.5]))}
    assert checks["tasknet Z=3: worst of 3 seeds within 1 pt"]
    assert checks["goal: tasknet Z=3 mean within 0.5 pt"] is False  # mean 0.63
    assert checks["tasknet Z=1: worst of 3 seeds within 1.5 pt"]
    assert checks["goal: tasknet Z=1 worst within 1 pt"] is False
    checks = {n: ok for n, ok, _ in check_targets(_rows([0.2, 1.1, 0.1], [0.5, 0.5, 0.5]))}
    assert checks["tasknet Z=3: worst of 3 seeds within 1 pt"] is False  # one bad seed fails it


def test_a_missing_seed_fails_rather_than_being_averaged_away():
    rows = _rows([0.1, 0.1], [0.1, 0.1])
    rows[1]["z3"] = None
    checks = {n: (ok, d) for n, ok, d in check_targets(rows)}
    assert checks["tasknet Z=3: every seed measured"] == (False, "1 of 2 seeds")


def test_plan_gives_each_seed_its_own_home_pretraining_first(tmp_path):
    tasks = plan(tmp_path, [0, 5], 0.01)
    assert [t.name for t in tasks] == ["pretrain-seed0", "sweep-seed0", "pretrain-seed5", "sweep-seed5"]
    sw = tasks[-1]
    assert sw.after == "pretrain-seed5" and sw.argv[sw.argv.index("--seed") + 1] == "5"
    assert sw.argv[sw.argv.index("--z") + 1] == "1,3"  # one sweep: Z = 3 refines its Z = 1 byte
    assert sw.argv[sw.argv.index("--out") + 1] == str(tmp_path / "seed5" / "sweep")


def test_a_failed_command_skips_what_needs_it(tmp_path):
    # a recipe that does not exist: the CLI refuses it in one line, exit 2, before any work
    bad = Task("pretrain-seed0", 0, ["pretrain", "no-such-recipe"], 3, log=tmp_path / "p.log")
    dep = Task("z1-seed0", 0, ["--help"], 2, after="pretrain-seed0", log=tmp_path / "z.log")
    ok = Task("other", 1, ["--help"], 1, log=tmp_path / "o.log")
    run_tasks([bad, dep, ok], Path(tmp_path), jobs=2, poll_s=0.1)
    assert bad.rc == 2 and "no-such-recipe" in (tmp_path / "p.log").read_text()
    assert dep.rc == -1 and not (tmp_path / "z.log").exists()
    assert ok.rc == 0 and "Usage" in (tmp_path / "o.log").read_text()


def test_a_task_waiting_on_nothing_known_is_skipped_not_waited_on_forever(tmp_path):
    orphan = Task("z3-seed9", 9, ["--help"], 1, after="pretrain-seed9", log=tmp_path / "z.log")
    run_tasks([orphan], Path(tmp_path), jobs=1, poll_s=0.1)
    assert orphan.rc == -1 and not (tmp_path / "z.log").exists()
