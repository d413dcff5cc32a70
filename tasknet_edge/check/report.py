"""The emulated check's report: one :class:`OpResult` per operation, the :class:`CheckReport` with its counts and
verdicts, its JSON (``to_dict``) and its log in the layout of ``edgetpu_compiler -s``, labelled as an emulation.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasknet_edge.check import facts
from tasknet_edge.check.facts import EMULATED_COMPILER_VERSION, MAPPED, SUBGRAPH, format_size
from tasknet_edge.store.artifacts import ensure_writable_dir, write_json, write_text

RULE_SET = (f"tasknet-edgetpu-emu 2.1 (Edge TPU Compiler {EMULATED_COMPILER_VERSION}, TFLite 2.5.0 op versions, "
            "partition by data dependency, resize on the input grid)")
LIMITATIONS = (
    "It decides from the file alone: full-integer or not, operation and operation-version support, static "
    "shapes, the rank rule, the documented per-operation constraints, the partition by data dependency (an "
    "operation runs on the CPU when it cannot be mapped or reads the output of a CPU operation), and "
    "parameter bytes against a budget.",
    "It cannot promise that the real compiler maps the same operations: the compiler has undisclosed size and "
    "precision limits (large RESHAPEs, the RESIZE limits assumed here, TRANSPOSE, very large activations); "
    "where it assumes, the assumptions below say from what.",
    f"It cannot promise the exact on-chip/off-chip split: caching is modelled {facts.CACHING_MODEL}; the room "
    "the real compiler offers varies by model (6.9-7.9 MiB in most real logs, 1.1-1.9 MiB in some).",
    "It gives no latency; run the model on a real Edge TPU for that.",
)



@dataclass(frozen=True)
class OpResult:
    """The emulated verdict for one operation, in execution order."""

    index: int
    op: str
    version: int
    status: str
    reason: str = ""
    hint: str = ""
    output: str = ""
    rule: str = ""  # the documentation line behind the status (see rules.RULES and facts)
    custom: str | None = None
    outputs: tuple[str, ...] = ()  # names of all output tensors (``output`` is the first)
    producers: tuple[int, ...] = ()  # the op that wrote each activation input, -1 for a model input
    via: int | None = None  # for a data-dependency verdict: the CPU op whose output it reads

    @property
    def on_edgetpu(self) -> bool:
        return self.status == MAPPED

    @property
    def label(self) -> str:
        """The op name, with the custom code for custom ops (how golden placements are compared)."""
        return f"CUSTOM:{self.custom}" if self.op == "CUSTOM" else self.op

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "op": self.op, "custom": self.custom, "version": self.version,
                "status": self.status, "on_edgetpu": self.on_edgetpu, "reason": self.reason, "hint": self.hint,
                "output": self.output, "rule": self.rule, "via": self.via}


def operator_table(rows: Iterable[tuple[str, str]]) -> list[dict[str, Any]]:
    """Group (op, status) pairs into the compiler's Operator/Count/Status rows, in order of first appearance."""
    counts: dict[tuple[str, str], int] = {}
    for key in rows:
        counts[key] = counts.get(key, 0) + 1
    return [{"op": op, "count": n, "status": status} for (op, status), n in counts.items()]


def _table_lines(rows: list[dict[str, Any]]) -> list[str]:
    lines = [f"{'Operator':<31}{'Count':<11}Status", ""]
    lines += [f"{r['op']:<31}{r['count']!s:<11}{r['status']}" for r in rows]
    return lines


@dataclass
class CheckReport:
    """Everything the emulated compiler decided about one model; ``to_dict`` is the JSON the export reads."""

    model_name: str
    model_path: str | None
    input_size_bytes: int
    on_chip_budget_bytes: int
    model_ops: int = 0
    ops: list[OpResult] = field(default_factory=list)
    fatal: str | None = None
    fatal_details: list[str] = field(default_factory=list)
    fatal_log: list[str] = field(default_factory=list)
    param_bytes: int = 0
    on_chip_param_bytes: int = 0
    off_chip_param_bytes: int = 0
    off_chip_min_param_bytes: int = 0  # what any layer-wise packing must stream: max(0, params - budget)
    model_param_bytes: int = 0
    largest_activation_bytes: int = 0
    cut_index: int | None = None
    changes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    elapsed_ms: float = 0.0
    real_compiler: dict[str, Any] | None = None
    rule_set: str = RULE_SET

    # counts -----------------------------------------------------------------------------------------------
    @property
    def ops_total(self) -> int:
        """Operations in the main subgraph (a rejected model has no per-operation verdicts, so none map)."""
        return self.model_ops

    @property
    def ops_on_edgetpu(self) -> int:
        return sum(r.on_edgetpu for r in self.ops)

    @property
    def ops_on_cpu(self) -> int:
        return self.ops_total - self.ops_on_edgetpu

    @property
    def edgetpu_subgraphs(self) -> int:
        return 1 if self.ops_on_edgetpu else 0

    @property
    def on_chip_remaining_bytes(self) -> int:
        return max(self.on_chip_budget_bytes - self.on_chip_param_bytes, 0)

    @property
    def operators(self) -> list[dict[str, Any]]:
        return operator_table((r.op, r.status) for r in self.ops)

    @property
    def cut(self) -> OpResult | None:
        """The first operation that cannot be mapped for its own reasons (not for depending on the CPU)."""
        return None if self.cut_index is None else self.ops[self.cut_index]

    def placement(self) -> dict[str, bool]:
        """Output tensor name -> whether the emulation computes it on the Edge TPU (compare with
        :func:`compiled_placement`)."""
        return {name: r.on_edgetpu for r in self.ops for name in r.outputs}

    def cpu_ops(self) -> Counter[str]:
        """The multiset of operations left on the CPU, labelled as in a compiled model (golden tests)."""
        return Counter(r.label for r in self.ops if not r.on_edgetpu)

    # verdicts ---------------------------------------------------------------------------------------------
    @property
    def emulated_exit_code(self) -> int:
        """2: the compiler would reject the model; 1: some ops run on the CPU or parameters stream; 0: all fit."""
        if self.fatal is not None:
            return 2
        return 1 if self.ops_on_cpu or self.off_chip_param_bytes else 0

    @property
    def emulated_verdict(self) -> str:
        return {0: "mapped", 1: "partial", 2: "rejected"}[self.emulated_exit_code]

    @property
    def exit_code(self) -> int:
        """The real compiler's verdict when one ran and could be read, else the emulation's."""
        real = self.real_compiler
        if real and real.get("exit_code") is not None:
            return int(real["exit_code"])
        return self.emulated_exit_code

    @property
    def verdict(self) -> str:
        return {0: "mapped", 1: "partial", 2: "rejected"}[self.exit_code]

    def summary(self) -> str:
        """One line that says what the verdict means."""
        if self.fatal is not None:
            return f"rejected: {self.fatal}"
        parts = []
        if self.ops_on_cpu:
            parts.append(f"{self.ops_on_cpu} of {self.ops_total} operations run on the CPU")
        else:
            parts.append(f"all {self.ops_total} operations map to the Edge TPU")
        if self.off_chip_param_bytes:
            parts.append(f"{format_size(self.off_chip_param_bytes)} of parameters stream from host memory "
                         f"(budget {format_size(self.on_chip_budget_bytes)})")
        else:
            parts.append(f"the parameters ({format_size(self.param_bytes)}) fit the "
                         f"{format_size(self.on_chip_budget_bytes)} on-chip budget")
        return f"{self.emulated_verdict}: " + "; ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        cut = self.cut
        return {
            "emulated": True,
            "rule_set": self.rule_set,
            "emulated_compiler_version": EMULATED_COMPILER_VERSION,
            "model": self.model_name,
            "model_path": self.model_path,
            "input_size_bytes": self.input_size_bytes,
            "verdict": self.verdict,
            "exit_code": self.exit_code,
            "emulated_verdict": self.emulated_verdict,
            "emulated_exit_code": self.emulated_exit_code,
            "summary": self.summary(),
            "fatal": self.fatal,
            "fatal_details": list(self.fatal_details),
            "ops_total": self.ops_total,
            "ops_on_edgetpu": self.ops_on_edgetpu,
            "ops_on_cpu": self.ops_on_cpu,
            "edgetpu_subgraphs": self.edgetpu_subgraphs,
            "param_bytes": self.param_bytes,
            "on_chip_param_bytes": self.on_chip_param_bytes,
            "off_chip_param_bytes": self.off_chip_param_bytes,
            "off_chip_min_param_bytes": self.off_chip_min_param_bytes,
            "caching_model": facts.CACHING_MODEL,
            "partition_rule": facts.DOC_PARTITION,
            "on_chip_budget_bytes": self.on_chip_budget_bytes,
            "on_chip_remaining_bytes": self.on_chip_remaining_bytes,
            "model_param_bytes": self.model_param_bytes,
            "largest_activation_bytes": self.largest_activation_bytes,
            "operators": self.operators,
            "cut": None if cut is None else cut.to_dict(),
            "cpu_ops": dict(sorted(self.cpu_ops().items())),
            "changes": list(self.changes),
            "warnings": list(self.warnings),
            "ops": [r.to_dict() for r in self.ops],
            "limitations": list(LIMITATIONS),
            "assumptions": [{"name": n, "statement": st, "derived_from": src} for n, st, src in facts.ASSUMPTIONS],
            "elapsed_ms": round(self.elapsed_ms, 3),
            "real_compiler": self.real_compiler,
        }

    def log_name(self) -> str:
        return f"{Path(self.model_name).stem}_edgetpu_check.log"

    def to_log(self) -> str:
        """The report in the layout of ``edgetpu_compiler -s``, headed and footed as an emulation."""
        lines = [
            f"EMULATION -- not edgetpu_compiler output. Rule set: {self.rule_set}.",
            f"Edge TPU Compiler version {EMULATED_COMPILER_VERSION} (emulated)",
        ]
        if self.fatal is not None:
            lines += self.fatal_log or [f"Invalid model: {self.model_name}", self.fatal]
        else:
            lines += [
                "",
                f"Model compiled successfully in {self.elapsed_ms:.0f} ms (emulated: analysed, nothing was "
                "compiled).",
                "",
                f"Input model: {self.model_name}",
                f"Input size: {format_size(self.input_size_bytes)}",
                "Output model: none (the emulation writes no compiled model)",
                f"On-chip memory used for caching model parameters: {format_size(self.on_chip_param_bytes)}",
                "On-chip memory remaining for caching model parameters: "
                f"{format_size(self.on_chip_remaining_bytes)}",
                "Off-chip memory used for streaming uncached model parameters: "
                f"{format_size(self.off_chip_param_bytes)}",
                f"Number of Edge TPU subgraphs: {self.edgetpu_subgraphs}",
                f"Total number of operations: {self.ops_total}",
                f"Operation log: {self.log_name()}",
                "",
            ]
            if self.ops_on_cpu:
                lines += [
                    "Model successfully compiled (emulated) but not all operations are supported by the Edge "
                    "TPU. A "
                    "percentage of the model will instead run on the CPU, which is slower. If possible, "
                    "consider updating your model to use only operations supported by the Edge TPU. For "
                    "details, visit g.co/coral/model-reqs.",
                ]
            lines += [
                f"Number of operations that will run on Edge TPU: {self.ops_on_edgetpu}",
                f"Number of operations that will run on CPU: {self.ops_on_cpu}",
                "",
                *_table_lines(self.operators),
            ]
        lines += ["", f"Verdict (emulated): {self.summary()} -> exit code {self.emulated_exit_code}"]
        for extra in self.fatal_details[1:]:
            lines.append(f"  also: {extra}")
        lines += self._cut_lines()
        if self.changes:
            lines.append("What to change:")
            lines += [f"  - {c}" for c in self.changes]
        if self.warnings:
            lines.append("Warnings:")
            lines += [f"  - {w}" for w in self.warnings]
        lines += ["", *self._real_lines(), "", "What this emulation cannot promise:"]
        lines += [f"  - {x}" for x in LIMITATIONS]
        lines.append("What it assumes where Coral's documentation is silent (and from what):")
        lines += [f"  - {n}: {st} [from: {src}]" for n, st, src in facts.ASSUMPTIONS]
        return "\n".join(lines) + "\n"

    def _cut_lines(self) -> list[str]:
        """Where the graph is cut, what depends on the cut, and what maps after it in file order."""
        cut = self.cut
        if cut is None:
            return []
        later = self.ops[cut.index + 1:]
        dependent = sum(r.status == SUBGRAPH for r in self.ops)
        after_mapped = sum(r.on_edgetpu for r in later)
        where = f" (output '{cut.output}')" if cut.output else ""
        lines = [f"Graph cut: the Edge TPU subgraph stops at operation #{cut.index} {cut.label} v{cut.version}"
                 f"{where}: {cut.status}: {cut.reason}. The {dependent} operation(s) that depend on a CPU "
                 f"operation run on the CPU too; {after_mapped} later operation(s) that do not depend on one "
                 "still map."]
        own = [r for r in later if not r.on_edgetpu and r.status != SUBGRAPH]
        if own:
            lines.append("Also on the CPU for their own reasons: " + ", ".join(
                f"#{r.index} {r.label} ({r.status})" for r in own[:8]) + (" ..." if len(own) > 8 else ""))
        return lines

    def _real_lines(self) -> list[str]:
        real = self.real_compiler
        if real is None:
            return ["Real edgetpu_compiler: not on PATH, so only the emulation ran."]
        if real.get("error"):
            return [f"Real edgetpu_compiler ({real.get('path')}): {real['error']}"]

        def cell(v: Any) -> str:
            return "-" if v is None else str(v)

        def size(v: Any) -> str:
            return "-" if v is None else format_size(v)

        rows = [
            ("verdict", f"{self.emulated_verdict} ({self.emulated_exit_code})",
             f"{real.get('verdict')} ({cell(real.get('exit_code'))})"),
            ("fatal", cell(self.fatal), cell(real.get("fatal"))),
            ("operations", str(self.ops_total), cell(real.get("ops_total"))),
            ("on Edge TPU", str(self.ops_on_edgetpu), cell(real.get("ops_on_edgetpu"))),
            ("on CPU", str(self.ops_on_cpu), cell(real.get("ops_on_cpu"))),
            ("on-chip parameters", format_size(self.on_chip_param_bytes), size(real.get("on_chip_param_bytes"))),
            ("off-chip parameters", format_size(self.off_chip_param_bytes),
             size(real.get("off_chip_param_bytes"))),
        ]
        head = f"real {real.get('version') or '?'}"
        lines = [f"Side by side with the real edgetpu_compiler ({real.get('path')}):",
                 f"  {'':<22}{'emulated':<28}{head}"]
        lines += [f"  {k:<22}{a:<28}{b}" for k, a, b in rows]
        agree = real.get("agrees_with_emulation")
        lines.append("  The verdicts agree." if agree else "  The verdicts DIFFER; the report's exit code follows "
                     "the real compiler.")
        return lines



def report_paths(report: CheckReport, out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Where :func:`write_report` puts ``<model>_edgetpu_check.log`` and ``.json``."""
    base = Path(out_dir) / Path(report.model_name).stem
    return base.with_name(base.name + "_edgetpu_check.log"), base.with_name(base.name + "_edgetpu_check.json")


def write_report(report: CheckReport, out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write the log and the JSON atomically into ``out_dir``; returns their paths."""

    ensure_writable_dir(out_dir)
    log_path, json_path = report_paths(report, out_dir)
    write_text(log_path, report.to_log())
    write_json(json_path, report.to_dict())
    return log_path, json_path
