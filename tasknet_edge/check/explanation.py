"""Why one operation went where it went (``tasknet check MODEL --explain OP_INDEX``): its status, the reason,
the documentation line or emulation assumption behind it, and for a data-dependency verdict the chain of CPU
operations back to the one that is on the CPU for its own reason."""

from __future__ import annotations

import re
from typing import Any

from tasknet_edge.check import facts
from tasknet_edge.check.report import CheckReport, OpResult
from tasknet_edge.errors import UserError

_ASSUMPTION = re.compile(r"assumption '([a-z-]+)'")
_BY_NAME = {name: (statement, source) for name, statement, source in facts.ASSUMPTIONS}


def _where(r: OpResult) -> str:
    return "the Edge TPU" if r.on_edgetpu else "the CPU"


def _dependency_chain(report: CheckReport, r: OpResult) -> list[OpResult]:
    """``r`` and the CPU ops it depends on, each reading the next one's output, ending at an op that is on the
    CPU for its own reason."""
    chain = [r]
    while chain[-1].via is not None:
        chain.append(report.ops[chain[-1].via])
    return chain


def _inputs_from(report: CheckReport, r: OpResult) -> str:
    if not r.producers:
        return "constants only"
    parts = [("the model input" if p < 0 else f"#{p} {report.ops[p].label} (on {_where(report.ops[p])})")
             for p in dict.fromkeys(r.producers)]
    return ", ".join(parts)


def explain(report: CheckReport, index: int) -> dict[str, Any]:
    """The explanation of operation ``index`` as a dict (``format_explanation`` prints it); a UserError for an
    index the model does not have."""
    if report.fatal is not None:
        return {"index": index, "model": report.model_name, "where": "rejected", "fatal": report.fatal,
                "why": f"the compiler would reject the whole model ({report.fatal}); no operation is placed",
                "details": list(report.fatal_details)}
    if not 0 <= index < len(report.ops):
        raise UserError(f"--explain {index}: {report.model_name} has {len(report.ops)} operations; valid: 0 to "
                        f"{len(report.ops) - 1}")
    r = report.ops[index]
    chain = _dependency_chain(report, r)
    names = list(dict.fromkeys(n for x in chain for n in _ASSUMPTION.findall(x.reason)))
    out: dict[str, Any] = {
        "index": r.index, "op": r.label, "version": r.version, "output": r.output, "where": _where(r),
        "status": r.status, "why": r.reason or "every documented constraint of this operation holds",
        "rule": r.rule, "inputs_from": _inputs_from(report, r), "what_to_change": r.hint or None,
        "assumptions": [{"name": n, "statement": _BY_NAME[n][0], "derived_from": _BY_NAME[n][1]}
                        for n in names if n in _BY_NAME],
        "chain": [{"index": x.index, "op": x.label, "status": x.status, "reason": x.reason} for x in chain[1:]],
        "is_cut": report.cut_index == r.index,
        "emulated": True,
    }
    if out["is_cut"]:
        out["dependents"] = sum(x.status == facts.SUBGRAPH for x in report.ops)
    return out


def format_explanation(e: dict[str, Any]) -> str:
    """The explanation as the lines ``tasknet check --explain`` prints."""
    if e["where"] == "rejected":
        return "\n".join([f"{e['model']}: {e['why']}", *[f"  {d}" for d in e["details"]]]) + "\n"
    where = f"{e['output']!r}" if e["output"] else "no output"
    lines = [f"Operation #{e['index']} {e['op']} v{e['version']} ({where}) runs on {e['where']} (emulated "
             "verdict).",
             f"  status: {e['status']}", f"  why: {e['why']}", f"  rule: {e['rule']}",
             f"  inputs from: {e['inputs_from']}"]
    for link in e["chain"]:
        lines.append(f"  <- #{link['index']} {link['op']}: {link['status']}: {link['reason']}")
    if e["is_cut"]:
        lines.append(f"  It is where the Edge TPU subgraph stops (the first op on the CPU for its own reason); "
                     f"{e['dependents']} operation(s) follow it to the CPU by data dependency.")
    for a in e["assumptions"]:
        lines.append(f"  assumption '{a['name']}': {a['statement']} (derived from: {a['derived_from']})")
    if e["what_to_change"]:
        lines.append(f"  what to change: {e['what_to_change']}")
    return "\n".join(lines) + "\n"
