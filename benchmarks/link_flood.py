"""The link under hostile peers: a legitimate robot's rate and p99 while a peer floods the server.

    python -m tasknet_edge.benchmarks.link_flood [RUN_OR_EXPORT_DIR] [--data test.npz] [--frames 300000]
        [--duration 10] [--rate 500] [--window 64] [--scenarios none,fresh-epochs,fresh-robots,wildcard]
        [--figures DIR] [--record NAME]

Without a run directory it uses the tiny test pair, exported once into ``--cache`` (the same pair the
test suite uses; about a minute the first time).  Scenarios and figures: :mod:`tasknet_edge.link.flood`.
Targets: under each attack the robot keeps >= 90% of its unattacked rate, p99 <
50 ms and no answer unlike the offline class.  Loopback only, every process bounded in time.  Writes
``docs/figures/link_flood.json`` (rows plus the full results) and prints one line per scenario.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

TARGET_RATE, TARGET_P99_MS = 0.90, 50.0


def _tiny(cache: Path) -> tuple[str, str]:
    """The tiny pair's export and its test split as an .npz (made once)."""
    import numpy as np

    from tasknet_edge.train.samples import cached_tiny_export

    t = cached_tiny_export(cache)
    npz = cache / "test.npz"
    if not npz.is_file():
        x, y = t["data"]["test"]
        np.savez(npz, x=x, y=y)
    return str(t["out_dir"]), str(npz)


def rows(result: dict[str, Any]) -> list[tuple[str, str]]:
    """One figure row per attacked scenario (and the unattacked baseline), with pass/FAIL against the targets."""
    out = []
    for s in result["scenarios"]:
        r = s["robot"]
        p99 = r["latency_ms_p99"]
        if s["scenario"] == "none":
            out.append(("link flood: legitimate robot, no attacker",
                        f"{r['messages_per_s']:.0f} msg/s, p99 {p99:.1f} ms, {r['mismatched']} mismatched"))
            continue
        ratio = s.get("rate_vs_no_attack")
        ok = (ratio is not None and ratio >= TARGET_RATE and p99 is not None and p99 < TARGET_P99_MS
              and r["mismatched"] == 0 and r["answered"] > 0)
        reached = sum(s["server_drops"].values())  # what got past Zenoh into the server's intake, all dropped
        out.append((f"link flood: legitimate robot under a {s['scenario']} peer "
                    f"({s['attack_frames']:,} frames sent at {s['attack_frames_per_s']:,.0f}/s, {reached:,} reached "
                    f"the server: {', '.join(f'{v:,} {k}' for k, v in s['server_drops'].items()) or 'none'})",
                    f"{r['messages_per_s']:.0f} msg/s ({100 * (ratio or 0):.0f}% of unattacked), p99 "
                    f"{p99 if p99 is not None else float('nan'):.1f} ms, {r['mismatched']} mismatched "
                    f"({'pass' if ok else 'FAIL'}: >= {TARGET_RATE:.0%}, < {TARGET_P99_MS:g} ms, 0 mismatched)"))
    return out


def main(argv: list[str] | None = None) -> int:
    from tasknet_edge.errors import UserError

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", nargs="?", default=None, help="a run with an export, or an export (default: tiny pair)")
    ap.add_argument("--data", default=None, help="inputs .npz (x, y) the robot replays (default: the run's split)")
    ap.add_argument("--limit", type=int, default=1000, help="distinct inputs the robot replays (default 1000)")
    ap.add_argument("--frames", type=int, default=300_000, help="attack frames per scenario at most (default 300000)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per scenario (default 10)")
    # a robot at a camera-like fixed rate, its window covering 128 ms of it: what it loses is service, not
    # this machine's CPU share (a saturating robot measures how the cores are split with the attacker)
    ap.add_argument("--window", type=int, default=64, help="the robot's messages in flight (default 64)")
    ap.add_argument("--rate", type=float, default=500.0,
                    help="the robot's messages/s (default 500; 0: as fast as its window allows)")
    ap.add_argument("--scenarios", default="none,fresh-epochs,fresh-robots,wildcard")
    ap.add_argument("--cache", default="/tmp/tasknet-link-flood", help="where the tiny pair is exported once")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    ap.add_argument("--record", default="link_flood", help="the record's name: FIGURES/NAME.json (default link_flood)")
    a = ap.parse_args(argv)
    try:
        from tasknet_edge.bench.figures import record
        from tasknet_edge.link.bench import prepare
        from tasknet_edge.link.flood import bench_flood

        run_dir, data = (a.run_dir, a.data) if a.run_dir else _tiny(Path(a.cache))
        prep = prepare(run_dir, data, a.limit)
        dep = prep["deployment"]
        result = bench_flood(dep.export_dir, prep["payloads"], prep["expected"], dep.codec_id,
                             scenarios=tuple(s.strip() for s in a.scenarios.split(",") if s.strip()),
                             frames=a.frames, duration_s=a.duration, window=a.window, rate_hz=a.rate or None)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    figure_rows = rows(result)
    for what, fig in figure_rows:
        print(f"{what}: {fig}")
    command = "python -m tasknet_edge.benchmarks.link_flood " + " ".join(argv if argv is not None else sys.argv[1:])
    path = record(a.record, command.strip(), figure_rows, out_dir=a.figures,
                  extra={"results": result, "server_model_messages_per_s": prep["server_model_messages_per_s"]})
    print(f"wrote {path}")
    return 0 if all("FAIL" not in f for _, f in figure_rows) else 1


if __name__ == "__main__":
    sys.exit(main())
