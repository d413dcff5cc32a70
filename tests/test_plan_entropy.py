"""``tasknet plan`` with entropy-coded message blocks: the costing keeps a categorical candidate only blocks
make fit (and says why), a scalar message never gets entropy bytes, the bytes measured after training are
the link's coder's bytes on the point's validation messages, and a point whose measured bytes break the link
never passes."""

from __future__ import annotations

import numpy as np
from test_deploy_plan import FakeTrainer

from tasknet_edge.codec import message as msg
from tasknet_edge.deploy_plan.choice import reason_line
from tasknet_edge.deploy_plan.constraints import Constraints
from tasknet_edge.deploy_plan.costing import Candidate, candidates, cost, feasible
from tasknet_edge.deploy_plan.search import Trained, successive_halving
from tasknet_edge.deploy_plan.trainer import WireMeasured
from tasknet_edge.deploy_plan.wire import entropy_estimate
from tasknet_edge.link import frame
from tasknet_edge.recipes import get_recipe


def _coded_bytes(q: np.ndarray, table: np.ndarray, block: int) -> float:
    """Bytes per message of ``q`` sent as the link sends entropy-coded blocks, encoded here for real."""
    frames = [frame.encode_block(0, i, len(q[i:i + block]), msg.code_block(q[i:i + block], table))
              for i in range(0, len(q), block)]
    return sum(map(len, frames)) / len(q)


def test_costing_keeps_a_candidate_only_entropy_coded_blocks_make_fit_and_says_why():
    # 960 bit/s at 10/s: at most 12 B a message; Z = 10 as int8 is 14 B framed
    c = Constraints(960.0, 10.0, block=32)
    cands = candidates(["stage1"], [10, 12], ["scalar", "categorical"])
    res = cost(get_recipe("mnist"), cands, c, check=None)
    by = {(r["z"], r["message"]): r for r in res["rows"]}
    cat, sca = by[(10, "categorical")], by[(10, "scalar")]
    assert cat["int8_bytes"] == sca["int8_bytes"] == 14 and not c.link_fits(14)
    assert not cat["reasons"] and cat["encoding"] == "entropy" and cat["entropy_source"] == "estimate"
    assert "int8 14 B framed" in cat["encoding_note"] and "blocks of 32, estimate, uniform prior" in cat["encoding_note"]
    # a scalar message is never given entropy bytes: dropped for its int8 bytes
    assert sca["entropy_bytes"] is None and sca["encoding"] == "int8"
    assert [x["constraint"] for x in sca["reasons"]] == ["link"] and "14 B int8" in sca["reasons"][0]["text"]
    # Z = 12 coded under a uniform prior still breaks the link: dropped, its estimate named
    assert [x["constraint"] for x in by[(12, "categorical")]["reasons"]] == ["link"]
    assert feasible(res, cands) == [Candidate(10, "categorical", "stage1")]
    # the estimate is never fewer bytes than the link's coder needs for any messages under a uniform prior
    uniform = msg.prior_table(np.zeros((10, msg.CODES)))
    rng = np.random.default_rng(0)
    for q in (np.zeros((32, 10), np.int8), np.full((32, 10), -128, np.int8),
              rng.integers(-128, 128, (32, 10)).astype(np.int8)):
        assert _coded_bytes(q, uniform, 32) <= cat["entropy_bytes"] == entropy_estimate(10, "categorical", 32)


def test_measured_bytes_are_the_links_coder_bytes_on_validation(mnist_home, tmp_path):
    """A real categorical point trained by the plan (a few steps: STUCK, but its bytes are real): the bytes
    the plan counts are its validation messages coded in blocks under its own prior table, encoded here."""
    from tasknet_edge.bench.wire_bytes import split_messages
    from tasknet_edge.deploy_plan.plan import Settings, run_plan
    from tasknet_edge.deploy_plan.report import format_table
    from tasknet_edge.store.runs import load_run
    from tasknet_edge.train.points import train_options

    recipe = get_recipe("mnist")
    opts = train_options(recipe, steps=12, limit=300, test_limit=100, progress=False, max_restarts=0)
    c = Constraints(8 * 10 * 4, 10.0, block=16)  # 4 B a message: Z = 2's int8 frame (6 B) does not fit
    s = Settings(["stage1"], [2], ["categorical"], rungs=1, check=False, export=False)
    res = run_plan(recipe, c, s, tmp_path / "plan", opts, home=mnist_home, log=lambda _m: None)
    (row,) = res["rows"]
    assert row["encoding"] == "entropy" and row["entropy_source"] == "measured" and row["block"] == 16
    run = load_run(row["run_dir"], home=mnist_home)
    q = split_messages(run, run.data.valid)
    assert row["messages"] == len(q) and row["wire_bytes"] == row["entropy_bytes"] == _coded_bytes(q, run.prior_table, 16)
    assert row["int8_bytes"] == 6 and "entropy/16" in format_table(res) and "meas." in format_table(res)


def test_a_point_whose_measured_bytes_break_the_link_never_passes():
    """The estimate let Z = 4 categorical in; measured after training its blocks are too large for the link, so
    it does not pass however accurate it is; measured smaller, it is the choice."""
    c = Constraints(8 * 10 * 5, 10.0, block=32)  # 5 B a message: Z = 4's int8 frame (8 B) does not fit
    small, large = Candidate(2, "categorical", "stage1"), Candidate(4, "categorical", "stage1")
    assert entropy_estimate(4, "categorical", 32) <= 5  # the costing keeps it

    class WithDirs(FakeTrainer):
        def __call__(self, cands, steps):
            return {k: Trained(t.score, t.train_seconds, t.steps, run_dir=k.key)
                    for k, t in super().__call__(cands, steps).items()}

    sizes = {small.key: 2.5, large.key: 5.9}
    measured = WireMeasured(WithDirs({small: 0.95, large: 0.99}, 90), c, 90,
                            measure_bytes=lambda d, b, home=None: {"entropy_bytes": sizes[d], "messages": 10})
    search = successive_halving([small, large], [90], measured, 0.96, margin=0.03, eta=3.0, log=lambda _m: None)
    got = search.rungs[-1].trained
    assert got[small].wire["fits"] and not got[large].wire["fits"]  # 5.9 B x 10/s = 472 bit/s > 400 bit/s
    assert got[large].wire["entropy_source"] == "measured" and search.choice is None
    sizes[large.key] = 4.0
    search = successive_halving([small, large], [90], measured, 0.96, margin=0.03, eta=3.0, log=lambda _m: None)
    assert search.choice == large
    # the chosen point's line says which bytes it is sent with
    row = {**search.rungs[-1].trained[large].wire, "label": large.label, "message_bytes": large.message_bytes,
           "valid_score": 0.99, "edgetpu_ms_estimate": 0.01, "check": None}
    line = reason_line(row, c, 0.995, True)
    assert "~4.00 B entropy-coded in blocks of 32, measured on validation" in line, line
    assert "320 bit/s of 400 bit/s" in line and "int8 frames of 8 B would not fit" in line
