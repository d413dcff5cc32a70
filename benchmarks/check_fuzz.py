"""Fuzz ``tasknet check`` with mutants of real models: the contract for files from strangers.

Each mutant (truncated, bytes flipped, 32-bit words replaced by plausible offsets and lengths, regions zeroed or
spliced from elsewhere; mostly inside the FlatBuffer tables rather than the weight data, where a flip is
harmless) goes through the CLI as a user would run it.  The contract: exit code 0, 1 or 2 only; an invalid
file gives exactly one ``error:`` line; never a traceback; no mutant takes more than 5 s; memory stays
bounded (peak RSS reported).  Prints the counts and writes them as JSON.

    python -m tasknet_edge.benchmarks.check_fuzz [--mutants 1200] [--seed 0] [--json runs/bench/check_fuzz.json] [MODEL ...]

Default models: the real models in tests/data/coral (DeepLab v3, PoseNet, the SSD head).
"""

from __future__ import annotations

import argparse
import json
import random
import resource
import signal
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = tuple(sorted(p for p in (ROOT / "tests" / "data" / "coral").glob("*.tflite")
                              if not p.stem.endswith("_edgetpu")))
HANG_S = 5.0
_WORDS = (0, 1, 2, 4, 8, 99, 127, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF)


class _Hang(BaseException):
    """Raised by the watchdog inside a mutant that runs past HANG_S (a BaseException: click lets it pass)."""


def _structure(data: bytes) -> list[tuple[int, int]]:
    """Byte ranges of the file outside the weight buffers (the tables, vectors and strings)."""
    import tflite

    model = tflite.Model.GetRootAs(data, 0)
    spans = []
    for i in range(model.BuffersLength()):
        b = model.Buffers(i)
        if b.DataLength():
            start = b._tab.Vector(b._tab.Offset(4))
            spans.append((start, start + b.DataLength()))
    out, pos = [], 0
    for a, z in sorted(spans):
        if a > pos:
            out.append((pos, a))
        pos = max(pos, z)
    if pos < len(data):
        out.append((pos, len(data)))
    return out


def mutants(seeds: list[bytes], count: int, seed: int = 0) -> Iterator[tuple[str, bytes]]:
    """``count`` (kind, bytes) mutants of ``seeds``, deterministic for a given ``seed``."""
    rng = random.Random(seed)
    regions = [_structure(s) for s in seeds]

    def position(k: int, data: bytearray, width: int) -> int:
        if rng.random() < 0.8 and regions[k]:
            a, z = rng.choice(regions[k])
            return max(0, min(rng.randrange(a, max(z, a + 1)), len(data) - width))
        return rng.randrange(0, max(len(data) - width, 1))

    kinds = ("truncate", "bytes", "words", "zero", "splice", "random-tail")
    for i in range(count):
        k = i % len(seeds)
        data = bytearray(seeds[k])
        kind = kinds[rng.randrange(len(kinds))]
        if kind == "truncate":
            data = data[:rng.randrange(0, len(data))]
        elif kind == "bytes":
            for _ in range(rng.randint(1, 16)):
                data[position(k, data, 1)] = rng.randrange(256)
        elif kind == "words":
            for _ in range(rng.randint(1, 8)):
                p = position(k, data, 4)
                value = rng.choice((*_WORDS, len(data), len(data) - 4, rng.randrange(2**32)))
                data[p:p + 4] = value.to_bytes(4, "little")
        elif kind == "zero":
            p = position(k, data, 1)
            data[p:p + rng.randint(1, 256)] = bytes(min(256, len(data) - p))[:len(data[p:p + 256])]
        elif kind == "splice":
            p, q, n = position(k, data, 1), position(k, data, 1), rng.randint(4, 512)
            chunk = data[q:q + n]
            data[p:p + len(chunk)] = chunk
        else:
            p = position(k, data, 1)
            data[p:] = rng.randbytes(rng.randint(0, 4096))
        yield kind, bytes(data)


def _alarm(signum: int, frame: FrameType | None) -> None:
    raise _Hang()


def run(models: list[Path], count: int, seed: int = 0) -> dict[str, Any]:
    """Run ``count`` mutants through ``tasknet check``; the figures and every contract breach."""
    from click.testing import CliRunner
    from tasknet_edge.cli.main import main

    seeds = [p.read_bytes() for p in models]
    runner = CliRunner()
    exits: Counter[int] = Counter()
    kinds: Counter[str] = Counter()
    breaches: list[dict[str, Any]] = []
    slowest = 0.0
    old = signal.signal(signal.SIGALRM, _alarm)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tasknet-fuzz-") as tmp:
        path, out = Path(tmp) / "mutant.tflite", Path(tmp) / "out"
        try:
            for i, (kind, data) in enumerate(mutants(seeds, count, seed)):
                path.write_bytes(data)
                t = time.perf_counter()
                signal.setitimer(signal.ITIMER_REAL, HANG_S)
                try:
                    res = runner.invoke(main, ["check", str(path), "--out", str(out)])
                except _Hang:
                    breaches.append({"mutant": i, "kind": kind, "breach": f"ran past {HANG_S} s"})
                    continue
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
                slowest = max(slowest, time.perf_counter() - t)
                kinds[kind] += 1
                exits[res.exit_code] += 1
                why = _breach(res)
                if why:
                    breaches.append({"mutant": i, "kind": kind, "breach": why, "exit": res.exit_code,
                                     "stderr": res.stderr[-300:]})
        finally:
            signal.signal(signal.SIGALRM, old)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"mutants": count, "seed": seed, "models": [p.name for p in models], "by_kind": dict(kinds),
            "exit_codes": {str(k): v for k, v in sorted(exits.items())}, "breaches": breaches,
            "slowest_s": round(slowest, 3), "total_s": round(time.perf_counter() - t_all, 1),
            "peak_rss_mib": round(rss / 1024, 1), "rss_growth_mib": round((rss - rss0) / 1024, 1)}


def _breach(res: Any) -> str | None:
    """What a CLI result does wrong against the contract, or None."""
    if res.exit_code not in (0, 1, 2):
        return f"exit code {res.exit_code}"
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        return f"uncaught {type(res.exception).__name__}: {res.exception}"
    if "Traceback" in res.output:
        return "a traceback in the output"
    if res.exit_code == 2 and not res.stdout:  # not a report: the file itself was refused
        lines = res.stderr.splitlines()
        if len(lines) != 1 or not lines[0].startswith("error: "):
            return f"{len(lines)} lines on stderr instead of one 'error:' line"
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="*", type=Path, help="real .tflite models to mutate")
    ap.add_argument("--mutants", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=Path("runs/bench/check_fuzz.json"),
                    help="where to write the figures")
    args = ap.parse_args()
    res = run(list(args.models or DEFAULT_MODELS), args.mutants, args.seed)
    print(f"{res['mutants']} mutants of {', '.join(res['models'])}: exit codes {res['exit_codes']}; "
          f"{len(res['breaches'])} contract breaches; slowest {res['slowest_s']} s (limit {HANG_S:.0f} s); "
          f"total {res['total_s']} s; peak RSS {res['peak_rss_mib']} MiB (+{res['rss_growth_mib']} MiB)")
    for b in res["breaches"][:10]:
        print("  BREACH", b)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, allow_nan=False, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
