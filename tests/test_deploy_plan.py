"""``tasknet plan``: constraint strings, costing without training (infeasible cuts dropped for the right
reasons), successive halving with a fake trainer of known accuracies, the chosen point meeting every
constraint, and the exit codes of bad input (2) and of constraints that cannot be met (4)."""

from __future__ import annotations

import json
import math

import pytest
from click.testing import CliRunner
from tasknet_edge.cli.main import main

from tasknet_edge.deploy_plan import constraints as cons
from tasknet_edge.deploy_plan.constraints import Constraints
from tasknet_edge.deploy_plan.costing import Candidate, candidates, cost, feasible
from tasknet_edge.deploy_plan.search import Trained, budgets, exhaustive, promote, successive_halving
from tasknet_edge.errors import EXIT_UNMET, UserError
from tasknet_edge.recipes import get_recipe


def test_constraint_strings_are_read_once_with_their_units():
    assert cons.parse_link("64kbit/s") == 64e3 and cons.parse_link("2Mbit/s") == 2e6
    assert cons.parse_rate("10/s") == cons.parse_rate("10Hz") == cons.parse_rate("10") == 10.0
    assert cons.parse_size("6MiB") == 6 * 2**20 and cons.parse_size("512KiB") == 512 * 1024
    assert cons.parse_duration("30m") == 1800 and cons.parse_duration("1h30m") == 5400
    assert cons.parse_duration("90s") == 90 and cons.parse_ms("20ms") == cons.parse_ms("20") == 20.0
    for parse, bad in ((cons.parse_rate, "0/s"), (cons.parse_rate, "ten"), (cons.parse_size, "9MiB"),
                       (cons.parse_size, "6"), (cons.parse_duration, "30"), (cons.parse_duration, "0m"),
                       (cons.parse_ms, "-1"), (cons.parse_drop, "101"), (cons.parse_link, "64kbit")):
        with pytest.raises(UserError, match="e.g.|valid|unit"):
            parse(bad)
    c = Constraints(64e3, 10.0)
    assert c.max_message_bytes() == 800 and c.link_fits(800) and not c.link_fits(801)
    assert math.isclose(c.spare(400), 0.5)


@pytest.mark.parametrize("args", [["--link", "64kbit"], ["--rate", "0/s"], ["--on-chip", "9MiB"],
                                  ["--budget", "30"], ["--robot-ms", "fast"], ["--max-drop", "-1"],
                                  ["--block", "0"], ["--block", "257"], ["--block", "8.5"]])
def test_bad_constraint_strings_exit_2_with_one_line(tmp_path, args):
    base = {"--link": "64kbit/s", "--rate": "10/s"}
    base.pop(args[0], None)
    flat = [x for kv in base.items() for x in kv]
    res = CliRunner().invoke(main, ["plan", "mnist", *flat, *args, "--out", str(tmp_path / "p")])
    assert res.exit_code == 2, res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output
    assert args[0] in res.output and "e.g." in res.output
    assert not (tmp_path / "p").exists()


def _fake_check(robot, calib_x, budget):
    """The emulated compiler's verdict, as if stage2's robot side held an op it cannot map."""
    n_convs = sum(1 for m in robot.modules() if type(m).__name__ == "Conv2d")
    bad = n_convs > 6
    return {"emulated": True, "ops_total": n_convs + 2, "ops_on_edgetpu": n_convs + 2 - bad,
            "ops_not_mapped": ["FAKE_OP"] if bad else []}


def test_costing_drops_infeasible_candidates_and_cuts_for_the_right_reasons():
    recipe = get_recipe("mnist")
    cands = candidates([None, "stem", "stage1", "stage2"], [1, 8], ["scalar"])
    free = cost(recipe, cands, Constraints(1e9, 1.0), check=None)
    by = {(r["cut"], r["z"]): r for r in free["rows"]}
    assert all(not r["reasons"] for r in free["rows"])  # nothing binds
    # limits between the cuts' own figures: the input codec's parameters, stage1's latency, Z = 8's bytes
    on_chip = by[("stem", 8)]["robot_param_bytes_int8"] + 1
    robot_ms = (by[("stage1", 8)]["edgetpu_ms_estimate"] + by[("stage2", 1)]["edgetpu_ms_estimate"]) / 2
    c = Constraints(8 * 10 * Candidate(4, "scalar", None).message_bytes, 10.0, robot_ms=robot_ms,
                    on_chip_bytes=on_chip)
    res = cost(recipe, cands, c, check=_fake_check)
    why = {(r["cut"], r["z"]): {x["constraint"] for x in r["reasons"]} for r in res["rows"]}
    assert by[("none", 1)]["robot_param_bytes_int8"] > on_chip  # the premise of the on-chip reason
    assert "on-chip" in why[("none", 1)]  # (its parameters beyond the chip also stream: slower)
    assert why[("stem", 1)] == set() and why[("stage1", 1)] == set()
    assert why[("stem", 8)] == {"link"} and why[("stage1", 8)] == {"link"}
    assert why[("stage2", 1)] == {"latency", "ops"}
    dropped = {s["cut"]: s["dropped_because"] for s in res["cuts"]}
    assert dropped["stem"] == [] and dropped["stage1"] == []
    assert any("on-chip" in t for t in dropped["none"])
    assert any("FAKE_OP" in t and "emulated" in t for t in dropped["stage2"])
    assert any(f"> {robot_ms:g} ms" in t for t in dropped["stage2"])
    assert feasible(res, cands) == [Candidate(1, "scalar", "stage1"), Candidate(1, "scalar", "stem")]


class FakeTrainer:
    """Known validation accuracies: each candidate approaches its own final accuracy as steps grow."""

    slots = 2

    def __init__(self, final: dict[Candidate, float], full: int):
        self.final, self.full = final, full
        self.calls: list[tuple[Candidate, int]] = []
        self.ledger: dict[str, Trained] = {}

    def accuracy(self, c: Candidate, steps: int) -> float:
        return self.final[c] - 0.05 * (1 - steps / self.full)

    def __call__(self, cands, steps):
        out = {}
        for c in cands:  # as the sweep trainer: a promoted point goes on from its checkpoint, charged once
            self.calls.append((c, steps))
            out[c] = Trained(self.accuracy(c, steps), train_seconds=float(steps), steps=steps)
            self.ledger[c.key] = out[c]
        return out


def _grid() -> dict[Candidate, float]:
    final = {}
    for cut, gain in ((None, 0.0), ("stage1", 0.004)):
        for z, acc in ((1, 0.90), (2, 0.95), (3, 0.975), (4, 0.984), (8, 0.988), (16, 0.99)):
            for kind, bonus in (("scalar", 0.0), ("categorical", 0.003)):
                final[Candidate(z, kind, cut)] = acc + gain + bonus
    return final


def test_successive_halving_keeps_the_best_and_stops_at_the_smallest_passing_message():
    final = _grid()
    steps = budgets(900, 3, 3.0)
    assert steps == [100, 300, 900]
    f, margin = 0.99, 0.0115
    threshold = f - margin
    fake = FakeTrainer(final, 900)
    search = successive_halving(list(final), steps, fake, threshold, margin=margin, eta=3.0, log=lambda _m: None)
    optimum = min((c for c in final if final[c] >= threshold), key=lambda c: (c.message_bytes, -final[c]))
    assert search.choice == optimum == Candidate(3, "categorical", "stage1")
    # each rung: at most 1/eta continue -- the smallest size within the drop of the rung's best, then the
    # best-scoring smaller messages; nothing larger than that size
    for rung in search.rungs[:-1]:
        assert rung.promoted == promote(rung, threshold, margin, 3.0)
        assert len(rung.promoted) <= math.ceil(len(rung.trained) / 3)
        scores = {c: t.score for c, t in rung.trained.items()}
        good = max(scores.values()) - margin
        bound = min(c.message_bytes for c, v in scores.items() if v >= good)
        assert max(c.message_bytes for c in rung.promoted) == bound
        smaller = sorted((c for c in scores if c.message_bytes < bound), key=lambda c: -scores[c])
        kept = [c for c in rung.promoted if c.message_bytes < bound]
        assert set(kept) == set(smaller[: len(kept)]) and (kept or not smaller)
    # smallest first with an early stop: no message larger than the answer trained at the full budget
    assert all(c.message_bytes <= optimum.message_bytes for c, s in fake.calls if s == 900)
    ex = FakeTrainer(final, 900)
    assert exhaustive(list(final), 900, ex, threshold).choice == optimum
    spent, full_cost = sum(t.train_seconds for t in fake.ledger.values()), sum(s for _, s in ex.calls)
    assert spent <= full_cost / 3, (spent, full_cost)


def test_successive_halving_treats_stuck_points_as_failures():
    a, b = Candidate(1, "scalar", None), Candidate(2, "scalar", None)

    class Stuck(FakeTrainer):
        def __call__(self, cands, steps):
            return {c: Trained(0.99, 1.0, steps, stuck=(c == a)) for c in cands}

    search = successive_halving([a, b], [10], Stuck({a: 1, b: 1}, 10), 0.5, margin=0.1, log=lambda _m: None)
    assert search.choice == b


class RecordingFake(FakeTrainer):
    """Accuracies in terms of f's own: the smaller the message, the further below f."""

    def __init__(self, f: float, full: int):
        super().__init__({}, full)
        self.f = f

    def accuracy(self, c: Candidate, steps: int) -> float:
        return self.f - 0.02 / c.z - (0.01 if c.cut is None else 0.0) - 0.01 * (steps < self.full)


def test_the_chosen_point_satisfies_every_constraint(mnist_home, tmp_path):
    from tasknet_edge.deploy_plan.plan import Settings, f_valid_score, run_plan
    from tasknet_edge.deploy_plan.report import format_table, write_outputs
    from tasknet_edge.train.context import build_context
    from tasknet_edge.train.points import train_options

    recipe = get_recipe("mnist")
    opts = train_options(recipe, steps=90, limit=400, test_limit=200, progress=False)
    c = Constraints(8 * 10 * 12, 10.0, robot_ms=1.0, max_drop=1.4)
    s = Settings([None, "stage1", "stage2"], [1, 2, 4, 8, 16], ["scalar"], rungs=2, check=False, export=False)
    ctx = build_context(recipe, cut=None, opts=opts, home=mnist_home, log=lambda _m: None)
    fake = RecordingFake(f=f_valid_score(ctx), full=90)
    res = run_plan(recipe, c, s, tmp_path / "plan", opts, home=mnist_home, trainer=fake, log=lambda _m: None)
    ch = res["chosen"]
    assert not ch["reasons"] and ch["wire_bytes"] * 8 * 10 <= c.link_bps and ch["encoding"] == "int8"
    assert ch["edgetpu_ms_estimate"] <= c.robot_ms and ch["robot_param_bytes_int8"] <= c.on_chip_bytes
    assert ch["valid_score"] >= res["f_valid_score"] - c.max_drop / 100 and ch["steps"] == 90
    # the smallest message within the drop: Z = 2 at a cut (f - 1 pt; promoted from the short rung, where it was
    # 2 pt below); Z = 16 (20 B) breaks the link and never trains
    assert (ch["cut"], ch["z"]) == ("stage1", 2), ch["label"]
    assert "pt below f" in ch["reason"] and "to spare" in ch["reason"] and ch["reproduce"].startswith("tasknet train")
    assert "--z 2 --cut stage1 --message scalar --steps 90" in ch["reproduce"]
    assert all(r["z"] != 16 for r in res["rows"])
    names = write_outputs(res, tmp_path / "plan")
    assert all((tmp_path / "plan" / n).is_file() for n in names)
    assert "chosen: cut stage1, Z = 2 scalar" in format_table(res)
    assert json.loads((tmp_path / "plan" / "plan.json").read_text())["chosen"]["label"] == ch["label"]


def test_constraints_that_cannot_be_met_exit_4_naming_the_binding_one(mnist_home, tmp_path):
    args = ["plan", "mnist", "--z", "1,2", "--cuts", "none,stage1", "--no-check", "--no-export", "--limit", "300",
            "--out", str(tmp_path / "p")]
    # 100 bit/s: even Z = 1 categorical in entropy-coded blocks of 32 (~1.34 B under a uniform prior) is too large
    res = CliRunner().invoke(main, [*args, "--link", "100bit/s", "--rate", "10/s"], catch_exceptions=False)
    assert res.exit_code == EXIT_UNMET == 4
    err = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "link: no message fits 100 bit/s" in err[0]
    assert "the smallest is ~1.34 B entropy-coded in blocks of 32, estimate, uniform prior (Z = 1 categorical)" in err[0]
    res = CliRunner().invoke(main, [*args, "--link", "200bit/s", "--rate", "10/s", "--messages", "scalar"],
                             catch_exceptions=False)
    err = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert res.exit_code == EXIT_UNMET and len(err) == 1 and "the smallest is 5 B int8 (Z = 1 scalar)" in err[0]
    res = CliRunner().invoke(main, [*args, "--link", "64kbit/s", "--rate", "10/s", "--robot-ms", "0.001"],
                             catch_exceptions=False)
    assert res.exit_code == EXIT_UNMET
    err = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "latency: no cut gives <= 0.001 ms: the fastest is an estimated" in err[0]
    assert json.loads((tmp_path / "p" / "plan.json").read_text())["unmet"]["constraint"] == "latency"


def test_only_the_command_line_and_benchmarks_import_the_planner():
    from test_imports import imported, package_modules

    mods = package_modules()
    users = {m for m, path in mods.items() if not m.startswith("tasknet_edge.deploy_plan")
             and any(i.startswith("tasknet_edge.deploy_plan") for i in imported(m, path, mods))}
    assert users and all(m.startswith(("tasknet_edge.cli.", "tasknet_edge.benchmarks.")) for m in users), users


def test_a_spent_time_budget_stops_the_search_with_the_best_established_point():
    import time

    final = _grid()

    class Slow(FakeTrainer):
        def __call__(self, cands, steps):
            time.sleep(0.05)
            return super().__call__(cands, steps)

    fake = Slow(final, 900)
    search = successive_halving(list(final), [100, 300, 900], fake, 0.9, margin=0.09, eta=3.0,
                                log=lambda _m: None, deadline=time.time() + 0.1)
    assert search.stopped and "time budget ran out in rung" in search.stopped
    assert len(search.rungs) < 3 or search.rungs[-1].skipped
    assert search.choice is None or search.choice in search.rungs[-1].trained


def test_promoted_points_go_on_from_their_short_rung_never_trained_twice(mnist_home, tmp_path, monkeypatch):
    """The sweep trainer at two rungs: the short rung trains every candidate part-way into the full budget's
    schedule; a promoted one goes on from its checkpoint (its history begins with the short rung's), and its
    seconds count once, both parts together."""
    import tasknet_edge.train.point as tr
    from tasknet_edge.deploy_plan.trainer import SweepTrainer
    from tasknet_edge.train.points import train_options

    monkeypatch.setattr(tr, "is_stuck", lambda *a: False)  # 4 steps on 400 images may sit near chance
    recipe = get_recipe("mnist")
    opts = train_options(recipe, steps=12, limit=400, test_limit=200, max_restarts=0, progress=False)
    trainer = SweepTrainer(recipe, tmp_path, opts, lam=0.01, full_steps=12, home=mnist_home, log=lambda _m: None)
    cands = [Candidate(2, "scalar", "stage1"), Candidate(4, "scalar", "stage1")]
    short = trainer(cands, 4)
    assert all(t.metrics["partial"] and t.steps == 4 and len(t.metrics["history"]) == 1 for t in short.values())
    assert all(t.score == t.metrics["history"][0]["valid_accuracy"] for t in short.values())
    kept = cands[1]
    full = trainer([kept], 12)[kept]
    assert not full.metrics.get("partial") and full.steps == 12 and full.score is not None
    assert full.metrics["history"][0] == short[kept].metrics["history"][0]  # went on, not from scratch
    assert len(full.metrics["history"]) == 3 and full.train_seconds > short[kept].train_seconds
    assert trainer.seconds() == full.train_seconds + short[cands[0]].train_seconds  # each point once
    again = trainer(cands, 4)  # a second plan: every point trained that far is reused
    assert all(t.reused for t in again.values()) and again[kept].score == short[kept].score
    # the partial one taken as it is, not resumed only to stop again (which charged it seconds each time)
    assert again[cands[0]].train_seconds == short[cands[0]].train_seconds


def test_when_no_survivor_passes_the_untried_candidates_of_the_same_size_follow_too():
    """The full rung's survivors all fail: the candidates never trained there that no rung ruled out go through
    another pass, those of the largest size tried included (another cut of the same bytes may pass)."""
    a, b, c = Candidate(2, "scalar", None), Candidate(2, "scalar", "stage1"), Candidate(4, "scalar", None)
    final = {a: 0.99, b: 0.80, c: 0.99}  # at the short rung b looks best and alone continues
    fake = FakeTrainer(final, 9)
    fake.slots = 1  # one point at a time: a wave of two would train c beside a
    fake.accuracy = lambda cand, steps: final[cand] if steps == 9 else {a: 0.5, b: 0.9, c: 0.5}[cand]
    search = successive_halving([a, b, c], [3, 9], fake, 0.95, margin=0.01, eta=3.0, log=lambda _m: None)
    assert search.rungs[0].promoted == [b, a] and search.passes == 2 and search.choice == a  # b first, alone
    assert (c, 9) not in fake.calls  # a passes first: the larger message never trains in full


def test_short_rungs_count_their_steps_after_the_slow_start():
    """The first rung ends past the learning rate's ramp (or the reconstruction-only warm-up), where a codec
    trained from scratch has left chance; the full budget stays the last rung."""
    from tasknet_edge.deploy_plan.plan import rung_budgets
    from tasknet_edge.train.budget import slow_start
    from tasknet_edge.train.points import train_options

    assert slow_start(0, 144) == 22 and slow_start(300, 900) == 225 and slow_start(200, 900) == 200 and slow_start(10, 900) == 135
    assert budgets(144, 3, 3.0, warmup=22) == [36, 63, 144] and budgets(900, 3, 3.0) == [100, 300, 900]
    opts = train_options(get_recipe("mnist"), steps=144, limit=2000, progress=False)
    steps = rung_budgets(opts, 2000, 3, 3.0)
    assert steps == [36, 63, 144] and steps[0] > slow_start(opts.warmup_steps, 144)


def test_points_at_chance_at_a_short_rung_are_not_promoted_nor_their_family_trained():
    """A family (cut and kind) whose largest message is at chance at a short rung trains no smaller message
    there; a smaller message at chance is not promoted although it scores best among the smaller ones."""
    scal = [Candidate(z, "scalar", None) for z in (1, 2, 4, 8)]
    cat = [Candidate(z, "categorical", None) for z in (1, 2, 4, 8)]
    short = {**{c: 0.1 for c in scal}, cat[0]: 0.2, cat[1]: 0.5, cat[2]: 0.9, cat[3]: 0.92}
    final = {**{c: 0.1 for c in scal}, cat[0]: 0.3, cat[1]: 0.6, cat[2]: 0.95, cat[3]: 0.97}
    fake = FakeTrainer(final, 9)
    fake.accuracy = lambda c, steps: final[c] if steps == 9 else short[c]
    search = successive_halving(scal + cat, [3, 9], fake, 0.93, margin=0.05, eta=2.0, floor=0.3,
                                log=lambda _m: None)
    first = search.rungs[0]
    assert scal[3] in first.trained and not any(c in first.trained for c in scal[:3])  # the yardstick alone
    assert set(scal) <= set(first.ruled_out)
    assert first.promoted == [cat[1], cat[2]]  # cat Z = 1 scores 0.2, below the floor 0.3: not promoted
    assert search.choice == cat[2] and (cat[3], 9) not in fake.calls
    # without a floor the same point at chance would have taken the place
    assert cat[0] in promote(first, 0.93, 0.05, 1.0)


def test_the_fallback_is_another_halving_pass_not_a_sweep():
    """The short rung is deceived (Z = 2 looks best, fails in full): the candidates left go through another
    pass of successive halving, which trains few of them in full, and finds the exhaustive optimum."""
    fam_a = {1: 0.5, 2: 0.9, 3: 0.92, 4: 0.97, 8: 0.98, 16: 0.99}
    final = {Candidate(z, "scalar", None): a for z, a in fam_a.items()}
    final |= {Candidate(z, "scalar", "stage1"): a - 0.1 for z, a in fam_a.items()}
    a2 = Candidate(2, "scalar", None)
    fake = FakeTrainer(final, 90)
    fake.accuracy = lambda c, steps: final[c] if steps == 90 else (0.95 if c == a2 else final[c] - 0.05)
    threshold = 0.95
    search = successive_halving(list(final), [10, 30, 90], fake, threshold, margin=0.03, eta=3.0, floor=0.3,
                                log=lambda _m: None)
    optimum = exhaustive(list(final), 90, FakeTrainer(final, 90), threshold).choice
    assert search.choice == optimum == Candidate(4, "scalar", None) and search.passes == 2
    in_full = {c for c, s in fake.calls if s == 90}
    assert a2 in in_full and len(in_full) <= 3, in_full  # the old fallback trained B2, A3, B3, A4, B4 in full
    assert all(c.z <= 4 for c in in_full)
