"""The emulated check's partitioner: one verdict per operation in execution order, the graph cut by data
dependency as the real compiler cuts it, the parameters of the Edge TPU subgraph cached layer by layer, and the
report's warnings.
"""

from __future__ import annotations

from tasknet_edge.check import facts
from tasknet_edge.check.facts import MAPPED, ON_CHIP_SRAM_BYTES, SUBGRAPH, format_size
from tasknet_edge.check.judge import Judge
from tasknet_edge.check.reader import Model, nbytes
from tasknet_edge.check.report import CheckReport, OpResult


def partition(m: Model, judge: Judge) -> tuple[list[OpResult], int | None]:
    """One verdict per op in execution order, partitioned by data dependency (``facts.DOC_PARTITION``): an op
    runs on the CPU when it cannot be mapped or reads a tensor a CPU op wrote; the float-input QUANTIZE and
    float-output DEQUANTIZE edges run on the CPU without pulling their neighbours along."""
    results: list[OpResult] = []
    on_cpu: dict[int, int] = {}  # tensor -> the CPU op that wrote it
    cut: int | None = None
    for op in m.ops:
        status, reason, hint, doc = judge.judge(op)
        output = m.tensors[op.outputs[0]].name if op.outputs else ""
        via = None
        if not judge.is_edge(op):
            dep = next((t for t in op.inputs if t in on_cpu), None)
            if status == MAPPED and dep is not None:
                status, hint, doc, via = SUBGRAPH, "", facts.DOC_PARTITION, on_cpu[dep]
                reason = (f"it reads '{m.tensors[dep].name}', written by operation #{via} on the CPU, and the "
                          "compiler makes a single Edge TPU subgraph (assumption 'partition')")
            elif status != MAPPED and cut is None:
                cut = op.index
            if status != MAPPED:
                on_cpu.update(dict.fromkeys(op.outputs, op.index))
        producers = tuple(judge.producer.get(t, -1) for t in judge.activations(op) if t not in op.outputs)
        results.append(OpResult(op.index, op.name, op.version, status, reason, hint, output, doc, op.custom,
                                tuple(m.tensors[t].name for t in op.outputs), producers, via))
    return results, cut


def analyse(m: Model, report: CheckReport) -> None:
    """Fill ``report``: model-level rejections first (as the compiler meets them), else the partition, the
    parameter split and the warnings."""
    judge = Judge(m)
    report.model_param_bytes = sum(len(b) for b in m.buffers[1:])
    findings = judge.fatal_findings(report.model_name)
    if findings:
        report.fatal = findings[0][0]
        report.fatal_details = [f"{line}: {detail}" for line, detail, _ in findings]
        report.fatal_log = findings[0][2]
        report.changes = list(dict.fromkeys(detail for _, detail, _ in findings))
        return
    report.ops, report.cut_index = partition(m, judge)
    report.changes = list(dict.fromkeys(r.hint for r in report.ops if r.hint))
    cache_parameters(m, judge, report)
    warn(m, report)


def cache_parameters(m: Model, judge: Judge, report: CheckReport) -> None:
    """Parameters of the Edge TPU subgraph, cached per layer, all or nothing (``facts.CACHING_MODEL``)."""
    seen: set[int] = set()
    on_chip = off_chip = largest = 0
    for op, res in zip(m.ops, report.ops, strict=True):
        if not res.on_edgetpu:
            continue
        layer = 0
        for t in judge.data_constants(op):
            b = m.tensors[t].buffer
            if b not in seen:
                seen.add(b)
                layer += len(m.buffers[b])
        if on_chip + layer <= report.on_chip_budget_bytes:
            on_chip += layer
        else:
            off_chip += layer
        for t in judge.activations(op):
            largest = max(largest, nbytes(m.tensors[t]))
    report.on_chip_param_bytes, report.off_chip_param_bytes = on_chip, off_chip
    report.param_bytes = on_chip + off_chip
    report.off_chip_min_param_bytes = max(0, report.param_bytes - report.on_chip_budget_bytes)
    report.largest_activation_bytes = largest


def warn(m: Model, report: CheckReport) -> None:
    room = ON_CHIP_SRAM_BYTES - report.on_chip_param_bytes
    if report.largest_activation_bytes > room:
        report.warnings.append(
            f"the largest activation on the Edge TPU is {format_size(report.largest_activation_bytes)}, more "
            f"than the {format_size(room)} of on-chip memory left after cached parameters; the real compiler "
            "may fail with 'Compilation failed due to large activation tensors in model.' or an internal error; "
            "reduce the input resolution or the channels before the cut")
    if report.off_chip_param_bytes:
        report.warnings.append(
            f"{format_size(report.off_chip_param_bytes)} of parameters do not fit the "
            f"{format_size(report.on_chip_budget_bytes)} on-chip budget and would stream from host memory on "
            f"every inference (slower); with whole layers cached first-fit in execution order (an assumed "
            f"order), any packing streams at least {format_size(report.off_chip_min_param_bytes)}; shrink the "
            "robot side or raise --budget-mib if the real compiler offers more room")
    if any(r.on_edgetpu and r.op.startswith("RESIZE_") for r in report.ops):
        report.warnings.append(
            "RESIZE_BILINEAR/RESIZE_NEAREST_NEIGHBOR map here on integer scales of the input grid with outputs "
            f"up to {format_size(facts.RESIZE_MAX_OUTPUT_BYTES)} (assumptions 'resize-grid', 'resize-size'); the "
            "real compiler's size/precision limit is not public, so it may keep them on the CPU")
    batch_dynamic = [t.name for t in m.tensors if t.signature and t.signature[:1] == (-1,)]
    if batch_dynamic:
        report.warnings.append(f"{len(batch_dynamic)} tensor(s) have a dynamic batch dimension (e.g. "
                               f"'{batch_dynamic[0]}'); the compiler uses the stored batch size")
    if m.subgraphs > 1:
        report.warnings.append(f"the model has {m.subgraphs} subgraphs; only the first (main) one is checked")


