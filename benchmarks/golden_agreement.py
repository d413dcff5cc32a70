"""On how many real compiler outputs the emulated Edge TPU check agrees.

For every pair ``X.tflite`` / ``X_edgetpu.tflite`` (a model and what Coral's real ``edgetpu_compiler`` made of
it) the multiset of operations the emulation leaves on the CPU is compared with the real one (every op of the
compiled file but ``edgetpu-custom-op``), and, by output tensor name, where each surviving tensor is computed.
A model without a compiled twin only counts as "accepted" (the real compiler compiled it, so the emulation
must not reject it).  Prints one line per model and writes the figures as JSON.

    python -m tasknet_edge.benchmarks.golden_agreement [DIR ...] [--json runs/bench/golden_agreement.json]

Default DIRs: tests/data/coral (shipped with the project) and ../shared/coral-golden when it exists.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tasknet_edge.bench.figures import record

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIRS = (ROOT / "tests" / "data" / "coral", ROOT.parent / "shared" / "coral-golden")


def golden_models(dirs: list[Path]) -> list[tuple[Path, Path | None]]:
    """(model, compiled twin or None) per model name, the first directory that holds a name winning."""
    found: dict[str, tuple[Path, Path | None]] = {}
    for d in dirs:
        for p in sorted(d.glob("*.tflite")):
            if p.stem.endswith("_edgetpu") or p.name in found:
                continue
            twin = p.with_name(f"{p.stem}_edgetpu.tflite")
            found[p.name] = (p, twin if twin.is_file() else None)
    return list(found.values())


def compare(model: Path, twin: Path | None) -> dict[str, Any]:
    """The emulation's placement of ``model`` against the real compiler's ``twin``."""
    from tasknet_edge.check.emulator import check_model
    from tasknet_edge.check.reader import compiled_cpu_ops, compiled_placement

    report = check_model(model, real_compiler=False)
    row: dict[str, Any] = {"model": model.name, "verdict": report.verdict, "fatal": report.fatal,
                           "ops_total": report.ops_total, "ops_on_edgetpu": report.ops_on_edgetpu,
                           "emulated_cpu_ops": dict(sorted(report.cpu_ops().items()))}
    if twin is None:
        row.update(real_cpu_ops=None, agrees=report.fatal is None, basis="no compiled twin: must be accepted")
        return row
    real_cpu = compiled_cpu_ops(twin)
    real_at = compiled_placement(twin)
    ours = report.placement()
    wrong = sorted(name for name, on_tpu in real_at.items() if name in ours and ours[name] != on_tpu)
    row.update(real_cpu_ops=dict(sorted(real_cpu.items())), tensors_compared=sum(n in ours for n in real_at),
               tensors_placed_differently=wrong, basis="CPU op multiset and placement by tensor name",
               agrees=report.cpu_ops() == real_cpu and not wrong)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="*", type=Path, help="folders of X.tflite / X_edgetpu.tflite pairs")
    ap.add_argument("--json", type=Path, default=Path("runs/bench/golden_agreement.json"),
                    help="where to write the figures")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args()
    dirs = args.dirs or [d for d in DEFAULT_DIRS if d.is_dir()]
    rows = [compare(m, t) for m, t in golden_models(dirs)]
    for r in rows:
        print(f"{'agrees ' if r['agrees'] else 'DIFFERS'} {r['model']}: emulated CPU {r['emulated_cpu_ops']}, "
              f"real {r['real_cpu_ops'] if r['real_cpu_ops'] is not None else '(no twin; accepted: ' + str(r['agrees']) + ')'}")
    pairs = [r for r in rows if r["real_cpu_ops"] is not None]
    summary = {"dirs": [str(d) for d in dirs], "pairs": len(pairs), "pairs_agree": sum(r["agrees"] for r in pairs),
               "unpaired": len(rows) - len(pairs), "unpaired_accepted": sum(r["agrees"] for r in rows
                                                                            if r["real_cpu_ops"] is None),
               "models": rows}
    print(f"agreement with the real edgetpu_compiler: {summary['pairs_agree']} of {summary['pairs']} compiled "
          f"pairs; {summary['unpaired_accepted']} of {summary['unpaired']} models without a twin accepted")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, allow_nan=False, indent=2) + "\n")
    print(f"wrote {args.json}")
    record("golden_agreement", "python -m tasknet_edge.benchmarks.golden_agreement",
           [("emulated Edge TPU check vs the real edgetpu_compiler (CPU placement, Coral's models)",
             f"{summary['pairs_agree']} of {summary['pairs']} compiled pairs agree; {summary['unpaired_accepted']} of "
             f"{summary['unpaired']} models without a twin accepted")], out_dir=args.figures)


if __name__ == "__main__":
    main()
