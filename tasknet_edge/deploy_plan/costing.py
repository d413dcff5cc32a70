"""Every candidate (cut x Z x message kind) costed with no training: the robot side the training would
build (the prefix up to the cut and the codec encoder :func:`tasknet_edge.train.context.build_codec`
makes), its exact MACs and int8 parameter bytes, the Edge TPU latency ESTIMATE of ``bench split``, its CPU
latency measured here (PyTorch float, one thread), the message's bytes on the link (int8 frames, or for a
categorical message whose int8 frame does not fit, entropy-coded blocks: :mod:`.wire`), and the EMULATED Edge
TPU compiler's verdict on the robot side converted to full-int8 TFLite (ops do not depend on the weights
or on Z, so it is judged once per cut and kind, at the largest Z).  A candidate that breaks a constraint
is dropped with the reason.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasknet_edge.deploy_plan.constraints import Constraints, format_rate
from tasknet_edge.deploy_plan.wire import bytes_text, int8_bytes, wire

CHECK_VERSION = 1  # bump when the robot side's export changes: cached verdicts are then judged again
NONE_CUT = "none"  # the codec on the input itself (no split of f)


@dataclass(frozen=True)
class Candidate:
    """One deployable point before training: where f is cut, how many bytes, and what they mean."""

    z: int
    message: str
    cut: str | None

    @property
    def message_bytes(self) -> int:
        """Bytes on the link per message sent as int8: Z bytes in a single-message frame
        (:mod:`tasknet_edge.link.frame`); :mod:`.wire` says when entropy-coded blocks are sent instead."""
        return int8_bytes(self.z)

    @property
    def cut_name(self) -> str:
        return self.cut or NONE_CUT

    @property
    def key(self) -> str:
        return f"{self.cut_name}/z{self.z}/{self.message}"

    @property
    def label(self) -> str:
        return f"cut {self.cut_name}, Z = {self.z} {self.message}"

    @property
    def order(self) -> tuple[int, str, str]:
        """Smallest message first, then by kind and cut."""
        return self.message_bytes, self.message, self.cut_name


def candidates(cuts: Sequence[str | None], zs: Sequence[int], messages: Sequence[str]) -> list[Candidate]:
    """Every combination, smallest message first."""
    return sorted({Candidate(int(z), m, c) for c in cuts for z in zs for m in messages}, key=lambda c: c.order)


def _robot_side(recipe, model, cut: str | None, z: int, message: str):
    """(robot module, prefix count, encoder count, codec input values) as training would build them."""
    import numpy as np
    import torch

    from tasknet_edge.codec.codec import RobotSide
    from tasknet_edge.codec.schemes import get_scheme, trains_on_expected_code
    from tasknet_edge.split.cut import split_model
    from tasknet_edge.split.macs import count
    from tasknet_edge.train.context import build_codec

    in_shape = tuple(recipe.input_shape)
    prefix, feature_shape = None, in_shape
    if cut is not None:
        sp = split_model(model, cut, in_shape)
        prefix, feature_shape = sp.prefix, tuple(sp.feature_shape)
    n_in = int(np.prod(feature_shape))
    if z > n_in:
        return None, None, None, n_in
    torch.manual_seed(0)
    codec = build_codec(recipe, feature_shape, z, variational=False, cut=cut, message=message,
                        softmax_gain=trains_on_expected_code(get_scheme("tasknet"), z, message)).eval()
    robot = RobotSide(codec.encoder, prefix).eval()
    pc = count(prefix, in_shape) if prefix is not None else None
    return robot, pc, count(codec.encoder, feature_shape), n_in


def _cpu_ms(robot, in_shape: tuple[int, ...], repeats: int = 5) -> float:
    """Median ms of one frame through the float robot side on one thread (what a robot CPU would run)."""
    import statistics
    import time

    import torch

    x = torch.rand(1, *in_shape, generator=torch.Generator().manual_seed(0))
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode():
            robot(x)
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                robot(x)
                times.append(time.perf_counter() - t)
    finally:
        torch.set_num_threads(old)
    return 1e3 * statistics.median(times)


def _reason(constraint: str, text: str) -> dict[str, str]:
    return {"constraint": constraint, "text": text}


def _reasons(row: dict[str, Any], c: Constraints) -> list[dict[str, str]]:
    """Why a costed candidate cannot be deployed under ``c`` (empty: it can)."""
    out = []
    if (why := link_reason(row, c)) is not None:
        out.append(why)
    if c.robot_ms is not None and row["edgetpu_ms_estimate"] > c.robot_ms:
        out.append(_reason("latency", f"an estimated {row['edgetpu_ms_estimate']:.3g} ms on the Edge TPU > "
                                      f"{c.robot_ms:g} ms"))
    if row["robot_param_bytes_int8"] > c.on_chip_bytes:
        out.append(_reason("on-chip", f"{row['robot_param_bytes_int8'] / 2**20:.2f} MiB of int8 parameters > "
                                      f"the on-chip {c.on_chip_bytes / 2**20:.2f} MiB"))
    check = row.get("check")
    if check is not None and check["ops_on_edgetpu"] < check["ops_total"]:
        out.append(_reason("ops", f"{check['ops_on_edgetpu']}/{check['ops_total']} ops mapped (emulated; on the "
                                  f"CPU: {', '.join(check['ops_not_mapped']) or '-'})"))
    return out


def link_reason(row: dict[str, Any], c: Constraints) -> dict[str, str] | None:
    """Why the bytes ``row`` is sent with do not fit the link at the message rate (None: they do)."""
    wb = row["wire_bytes"]
    if c.link_fits(wb):
        return None
    coded = "" if row["encoding"] == "int8" else f" (int8: {row['int8_bytes']} B framed)"
    return _reason("link", f"{bytes_text(row)}{coded} x {c.rate_hz:g}/s = {format_rate(c.wire_bps(wb))} > "
                           f"{format_rate(c.link_bps)}")


def encoding_note(row: dict[str, Any], c: Constraints) -> str | None:
    """Why a candidate is sent entropy-coded: its int8 frames do not fit the link (None: sent as int8)."""
    if row.get("encoding") != "entropy":
        return None
    return (f"int8 {row['int8_bytes']} B framed x {c.rate_hz:g}/s = {format_rate(c.wire_bps(row['int8_bytes']))} > "
            f"{format_rate(c.link_bps)}: sent as {bytes_text(row)}")


class CheckCache:
    """Emulated-compiler verdicts of robot sides, by recipe, cut, kind and Z, in one JSON file: a second
    plan (other constraints) converts nothing again."""

    def __init__(self, path: Path | None):
        self.path = path
        self.entries: dict[str, Any] = {}
        if path is not None and path.is_file():
            try:
                data = json.loads(path.read_text())
                self.entries = data.get("entries", {}) if data.get("version") == CHECK_VERSION else {}
            except (OSError, ValueError, AttributeError):
                self.entries = {}  # a damaged cache costs conversions, never a wrong verdict

    def get(self, key: str) -> dict[str, Any] | None:
        return self.entries.get(key)

    def put(self, key: str, value: dict[str, Any]) -> None:
        self.entries[key] = value
        if self.path is not None:
            from tasknet_edge.store.artifacts import write_json

            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_json(self.path, {"version": CHECK_VERSION, "entries": self.entries})


Check = Callable[[Any, Any, int], dict[str, Any]]


def cost(recipe, cands: Sequence[Candidate], c: Constraints, *, check: Check | None = None, calib_x=None,
         cache: CheckCache | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """One row per candidate (see the module docstring) with ``reasons`` (empty: feasible), and one summary
    per cut: a cut none of whose candidates is feasible is dropped with its reasons.  ``check``
    (:func:`tasknet_edge.bench.split.robot_check`, or None for no emulated check) judges the robot side
    converted with ``calib_x`` as calibration inputs."""
    from tasknet_edge.check.facts import edgetpu_estimate_ms
    from tasknet_edge.codec.message import encoder_outputs

    cache = cache or CheckCache(None)
    model = recipe.build_task_model().eval()
    in_shape = tuple(recipe.input_shape)
    input_bytes = math.prod(in_shape)
    rows, robots = [], {}
    for cand in cands:
        robot, pc, ec, n_in = _robot_side(recipe, model, cand.cut, cand.z, cand.message)
        row: dict[str, Any] = {"cut": cand.cut_name, "z": cand.z, "message": cand.message,
                               "message_bytes": cand.message_bytes, "codec_input_values": n_in, "check": None,
                               **wire(cand.z, cand.message, c)}
        row["encoding_note"] = encoding_note(row, c)
        rows.append(row)
        if robot is None:
            row["reasons"] = [_reason("z", f"Z = {cand.z} is larger than the codec's input ({n_in} values)")]
            continue
        macs = (pc.macs if pc else 0) + ec.macs
        pbytes = (pc.int8_bytes if pc else 0) + ec.int8_bytes
        row.update(robot_macs=macs, robot_params=(pc.params if pc else 0) + ec.params, robot_param_bytes_int8=pbytes,
                   edgetpu_ms_estimate=edgetpu_estimate_ms(macs, pbytes, input_bytes,
                                                           encoder_outputs(cand.z, cand.message),
                                                           budget_bytes=c.on_chip_bytes),
                   robot_cpu_ms=_cpu_ms(robot, in_shape))
        robots[cand] = robot
    if check is not None:
        _judge(recipe, rows, cands, robots, check, calib_x, c.on_chip_bytes, cache, log)
    for row in rows:
        if "reasons" not in row:
            row["reasons"] = _reasons(row, c)
    return {"constraints": c.to_dict(), "emulated_check": check is not None, "rows": rows,
            "cuts": cut_summaries(rows), "note": "edgetpu_ms_estimate is an ESTIMATE (bench split's model); "
                                                 "robot_cpu_ms is measured here (PyTorch float, one thread)"}


def _judge(recipe, rows: list[dict[str, Any]], cands: Sequence[Candidate], robots: dict, check: Check, calib_x,
           budget: int, cache: CheckCache, log: Callable[[str], None]) -> None:
    """Every row of a (cut, kind) gets the verdict on its largest buildable Z (ops do not depend on Z)."""
    largest: dict[tuple, Candidate] = {}
    for cand in robots:
        k = (cand.cut, cand.message)
        if k not in largest or cand.z > largest[k].z:
            largest[k] = cand
    verdicts = {k: {"at_z": top.z, **_checked(recipe, top, robots[top], check, calib_x, budget, cache, log)}
                for k, top in largest.items()}
    for row, cand in zip(rows, cands, strict=True):
        if cand in robots:
            row["check"] = verdicts[(cand.cut, cand.message)]


def _checked(recipe, cand: Candidate, robot, check: Check, calib_x, budget: int, cache: CheckCache,
             log: Callable[[str], None]) -> dict[str, Any]:
    key = f"{recipe.ref}|{cand.cut_name}|{cand.message}|z{cand.z}|{list(recipe.input_shape)}|{budget}"
    hit = cache.get(key)
    if hit is not None:
        return hit
    log(f"  emulated Edge TPU check of the robot side at cut {cand.cut_name}, {cand.message} Z = {cand.z} "
        f"(full-int8 TFLite conversion, tens of seconds)")
    res = check(robot, calib_x, budget)
    cache.put(key, res)
    return res


def cut_summaries(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cut: how many candidates are feasible, and (none being) the reasons of its least-failing one."""
    out = []
    for cut in dict.fromkeys(r["cut"] for r in rows):
        mine = [r for r in rows if r["cut"] == cut]
        ok = [r for r in mine if not r["reasons"]]
        closest = min(mine, key=lambda r: len(r["reasons"]))
        out.append({"cut": cut, "candidates": len(mine), "feasible": len(ok),
                    "dropped_because": [] if ok else [x["text"] for x in closest["reasons"]]})
    return out


def feasible(costing: dict[str, Any], cands: Sequence[Candidate]) -> list[Candidate]:
    """The candidates whose row has no reason against it, in the given order."""
    ok = {(r["cut"], r["z"], r["message"]) for r in costing["rows"] if not r["reasons"]}
    return [c for c in cands if (c.cut_name, c.z, c.message) in ok]
