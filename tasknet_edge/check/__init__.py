"""Emulated Edge TPU compiler check: judge a ``.tflite`` file the way ``edgetpu_compiler`` 16.0 would.

Why it exists: the real compiler ships only from Coral's apt repository, which these machines cannot reach,
yet every ``--target edgetpu`` export needs a verdict (which operations map, where the graph is cut, whether
the parameters fit on-chip).  This module reads the FlatBuffer through the ``tflite`` package -- no
TensorFlow, so it runs anywhere -- applies the public rules gathered in ``facts`` (one rule per
supported operation, registered in ``rules.RULES``, each citing the documentation line it implements),
partitions the graph by data dependency as the real compiler does, and labels its output as an emulation
with the rule-set version.  When a real ``edgetpu_compiler`` is on PATH it runs that as well and reports both
verdicts side by side.  ``benchmarks/golden_agreement.py`` and the golden tests measure the placement
against the real compiler's output on Coral's own models.

The package, one module per concept: ``facts`` (the published facts and the emulation's assumptions, no
numpy), ``reader`` (a budgeted FlatBuffer reader for untrusted files), ``rules`` (one rule per supported
operation), ``judge`` (the model-level requirements and each op's own verdict), ``partition`` (the cut by data
dependency, parameter caching, warnings), ``report`` (the log and JSON), ``explanation`` (why one op went where
it went), ``real_compiler`` (running and parsing a real compiler), ``emulator`` (the entry point).

Library use (the export calls this)::

    report = check_model("robot.tflite", on_chip_budget_bytes=6 * 1024 * 1024)
    report.exit_code, report.to_log(), report.to_dict()
"""

from __future__ import annotations

import importlib
from typing import Any

# Public names, imported on first use so that ``tasknet_edge.check.facts`` (read by the CLI at start-up) stays
# free of numpy and the tflite package.
_EXPORTS = {
    "check_model": "emulator", "CheckReport": "report", "OpResult": "report", "write_report": "report",
    "report_paths": "report", "InvalidModelError": "reader", "compiled_cpu_ops": "reader",
    "compiled_placement": "reader", "parse_compiler_output": "real_compiler", "run_real_compiler": "real_compiler",
    "explain": "explanation", "format_explanation": "explanation",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
