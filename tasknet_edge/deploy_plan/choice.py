"""The plan's answer in words: the one-line reason for the chosen point, the frontier of what was trained at
the full budget, and -- when the constraints cannot be met -- one line naming the binding constraint and
the closest feasible point.
"""

from __future__ import annotations

from typing import Any

from tasknet_edge.deploy_plan.constraints import Constraints, format_rate
from tasknet_edge.deploy_plan.costing import Candidate
from tasknet_edge.deploy_plan.wire import bytes_text


def ms(x: float) -> str:
    """Milliseconds readable at any size: 24.31, 0.0071."""
    return f"{x:.2f}" if x >= 0.1 else f"{x:.2g}"


def score_text(score: float, f_score: float, classification: bool) -> str:
    """'1.0 pt below f' (a classifier's accuracy) or 'validation task loss 0.012' (a regression)."""
    if not classification:
        return f"validation task loss {-score:.4g}"
    d = 100 * (f_score - score)
    return f"{abs(d):.1f} pt {'below' if d >= 0 else 'above'} f"


def reason_line(row: dict[str, Any], c: Constraints, f_score: float, classification: bool) -> str:
    """'cut stage1, Z = 2 categorical, 6 B int8: 0.4 pt below f at an estimated 0.01 ms, 23/23 ops mapped
    (emulated), 10 msg/s use 480 bit/s of 64 kbit/s (99% to spare)'."""
    check = row.get("check")
    mapped = (f", {check['ops_on_edgetpu']}/{check['ops_total']} ops mapped (emulated)" if check
              else ", ops not checked")
    wb = row["wire_bytes"]
    return (f"{row['label']}, {bytes_text(row)}: {score_text(row['valid_score'], f_score, classification)} on "
            f"validation at an estimated {ms(row['edgetpu_ms_estimate'])} ms on the Edge TPU{mapped}, "
            f"{c.rate_hz:g} msg/s use {format_rate(c.wire_bps(wb))} of {format_rate(c.link_bps)} "
            f"({100 * c.spare(wb):.0f}% to spare" + (f"; int8 frames of {row['int8_bytes']} B would not fit)"
                                                      if row["encoding"] == "entropy" else ")"))


def _closest(rows: list[dict[str, Any]]) -> str:
    best = min(rows, key=lambda r: (len(r["reasons"]), r["wire_bytes"]))
    return (f"the closest is cut {best['cut']}, Z = {best['z']} {best['message']}, which breaks only: "
            + "; ".join(x["text"] for x in best["reasons"]))


def binding_line(costing: dict[str, Any], c: Constraints) -> tuple[str, str]:
    """(constraint, one line) when no candidate survives the costing: the constraint every candidate breaks
    with the best any of them does, else the closest candidate and what it breaks."""
    rows = [r for r in costing["rows"] if "robot_macs" in r]
    if not rows:
        return "z", "no candidate Z fits the codec's input at any cut: " + costing["rows"][0]["reasons"][0]["text"]

    def all_break(name: str) -> bool:
        return all(any(x["constraint"] == name for x in r["reasons"]) for r in rows)

    if all_break("link"):
        r = min(rows, key=lambda r: r["wire_bytes"])
        return "link", (f"link: no message fits {format_rate(c.link_bps)} at {c.rate_hz:g}/s (at most "
                        f"{c.max_message_bytes()} B framed): the smallest is {bytes_text(r)} "
                        f"(Z = {r['z']} {r['message']}), {format_rate(c.wire_bps(r['wire_bytes']))}")
    if all_break("latency"):
        r = min(rows, key=lambda r: r["edgetpu_ms_estimate"])
        return "latency", (f"latency: no cut gives <= {c.robot_ms:g} ms: the fastest is an estimated "
                           f"{ms(r['edgetpu_ms_estimate'])} ms at cut {r['cut']} (Z = {r['z']} {r['message']})")
    if all_break("on-chip"):
        r = min(rows, key=lambda r: r["robot_param_bytes_int8"])
        return "on-chip", (f"on-chip: no robot side fits {c.on_chip_bytes / 2**20:.2f} MiB: the smallest has "
                           f"{r['robot_param_bytes_int8'] / 2**20:.2f} MiB at cut {r['cut']}")
    if all_break("ops"):
        r = max(rows, key=lambda r: r["check"]["ops_on_edgetpu"] / max(1, r["check"]["ops_total"]))
        return "ops", (f"ops: no robot side maps every op (emulated): the best maps {r['check']['ops_on_edgetpu']}/"
                       f"{r['check']['ops_total']} at cut {r['cut']} ({r['message']})")
    return "combined", "no candidate meets every constraint at once: " + _closest(rows)


def accuracy_line(rows: list[dict[str, Any]], c: Constraints, f_score: float, classification: bool,
                  steps: int) -> str:
    """No feasible candidate reaches the accuracy budget: the closest one, by validation score."""
    scored = [r for r in rows if r.get("valid_score") is not None and not r.get("stuck")]
    allowed = f"within {c.max_drop:g} pt of f ({100 * f_score:.2f}% on validation)" if classification \
        else f"at a validation task loss <= {c.max_drop:g}"
    if not scored:
        return f"accuracy: every candidate trained at {steps} steps is STUCK; none comes {allowed}"
    best = max(scored, key=lambda r: r["valid_score"])
    return (f"accuracy: no feasible candidate comes {allowed} at {steps} steps; the closest is {best['label']}, "
            f"{bytes_text(best)}: {score_text(best['valid_score'], f_score, classification)}")


def frontier(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows no other row beats on bytes, validation score and estimated robot latency at once."""
    scored = [r for r in rows if r.get("valid_score") is not None and not r.get("stuck")]

    def beats(a: dict[str, Any], b: dict[str, Any]) -> bool:
        ka = (a["wire_bytes"], -a["valid_score"], a["edgetpu_ms_estimate"])
        kb = (b["wire_bytes"], -b["valid_score"], b["edgetpu_ms_estimate"])
        return all(x <= y for x, y in zip(ka, kb, strict=True)) and ka != kb

    return [r for r in scored if not any(beats(o, r) for o in scored)]


def row_of(cand: Candidate, costing: dict[str, Any]) -> dict[str, Any]:
    """The costing row of ``cand``, with its label."""
    for r in costing["rows"]:
        if (r["cut"], r["z"], r["message"]) == (cand.cut_name, cand.z, cand.message):
            return {**r, "label": cand.label}
    raise KeyError(cand.key)
