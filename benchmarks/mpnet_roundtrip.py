"""Planning over the robot -> server link on loopback (Zenoh, tcp/127.0.0.1): does a robot that sends only
its obstacle message and (current, goal) step requests plan what the server's planner plans offline?

For every environment of a test split, the robot (:class:`tasknet_edge.link.plan_service.PlanClient`)
sends its int8 obstacle message once (the PyTorch robot half of a trained mpnet2d codec point), then runs
the recipe's planning loop itself (collision checks, contraction, replanning), asking the server
(:class:`~tasknet_edge.link.plan_service.PlanServer`, the codec's decoder and MPNet's planner) for every
proposed waypoint.  Offline, the same loop calls the same server step in-process, its dropout seeded as
the server seeds it at each obstacle message.  Recorded: success and cost both ways, how many problems
planned the very same path, requests, bytes each way and the link's time per problem.

    python -m tasknet_edge.benchmarks.mpnet_roundtrip --run runs/mpnet-targets/tasknet_z4_lam0.01
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import threading
import time
from pathlib import Path


def _pair(run: Path):
    from tasknet_edge.errors import UserError
    from tasknet_edge.planning.export import load_codec
    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.store.artifacts import read_json

    m = read_json(run / "metrics.json", "run metrics")
    if m.get("task_metric") != "planning_success" or m.get("z") is None:
        raise UserError(f"{run} is not a trained mpnet2d codec point (an uncompressed point has no codec)")
    rec = get_recipe("mpnet2d")
    net, info = rec.load_task_net()
    return rec, net, load_codec(run, info["state_sha256"]), m, info


def plan_both_ways(rec, net, codec, split, client, seed: int = 0, log=print) -> dict:
    """Plan every problem of ``split`` offline and over ``client``'s link, environment by environment."""
    import numpy as np
    import torch

    from tasknet_edge.planning import train as T
    from tasknet_edge.planning.deploy import server_step
    from tasknet_edge.planning.planner import Loop, plan_batch

    step = server_step(net, codec, rec.plan_dropout)
    with torch.no_grad():
        msgs = codec.message(T.embed(net.encoder, split.clouds)).numpy()
    out = {"offline_success": [], "link_success": [], "offline_cost": [], "link_cost": [], "same_path": []}
    planned = 0  # the server reseeds its dropout with seed + the number of obstacle messages before this one
    for e in range(len(split.clouds)):
        idx = np.nonzero(split.env == e)[0]
        if not len(idx):
            continue
        loop = Loop(**{**rec.loop_kwargs, "seed": seed + e})
        args = (np.zeros((len(idx), 1)), split.start[idx], split.goal[idx], split.lo[split.env[idx]],
                split.hi[split.env[idx]], loop)
        torch.manual_seed(seed + planned)
        off = plan_batch(lambda _z, c, g, m=msgs[e]: step(np.repeat(m[None], len(c), 0), c, g), *args)
        client.send_obstacle(msgs[e].tobytes())
        planned += 1
        link = plan_batch(client.step, *args)
        for k, r in (("offline", off), ("link", link)):
            out[f"{k}_success"] += r.success.tolist()
            out[f"{k}_cost"] += (r.cost / split.cost[idx]).tolist()
        out["same_path"] += [(a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
                             for a, b in zip(off.paths, link.paths, strict=True)]
        if e % 10 == 0:
            log(f"environment {e + 1}/{len(split.clouds)}: offline {np.mean(out['offline_success']):.3f}, "
                f"over the link {np.mean(out['link_success']):.3f}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/mpnet-targets/tasknet_z4_lam0.01", help="a trained mpnet2d codec point")
    ap.add_argument("--split", default="unseen", choices=("valid", "seen", "unseen", "ood"))
    ap.add_argument("--limit", type=int, default=None, help="the split's first N problems only")
    ap.add_argument("--figures", default=None, help="where to record the figures (default docs/figures)")
    args = ap.parse_args(argv)
    import numpy as np
    import torch

    from tasknet_edge.bench.figures import DEFAULT_DIR, record
    from tasknet_edge.errors import UserError
    from tasknet_edge.link import frame
    from tasknet_edge.link.bench import free_port
    from tasknet_edge.link.plan_service import PlanClient, PlanServer
    from tasknet_edge.link.transport import open_session
    from tasknet_edge.planning.deploy import server_step

    torch.set_num_threads(1)
    c0, t0 = time.process_time(), time.time()
    try:
        rec, net, codec, m, info = _pair(Path(args.run))
        if args.limit is not None and args.limit < 1:
            raise UserError(f"--limit {args.limit} must be >= 1")
        split = rec.planning_data(log=lambda _m: None)[0][args.split]
        split = split.head(args.limit) if args.limit else split
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cid = frame.codec_id(info["state_sha256"], m["codec_sha256"])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    s_session = open_session(listen=(endpoint,))
    r_session = open_session(connect=(endpoint,))
    env_seed = iter(range(len(split.clouds)))
    server = PlanServer(s_session, cid, codec.z, server_step(net, codec, rec.plan_dropout),
                        reseed=lambda: torch.manual_seed(next(env_seed)))
    stop = threading.Event()

    def serve() -> None:
        torch.set_num_threads(1)  # per thread: dropout's random masks depend on how many threads draw them
        server.serve(stop)
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        client = PlanClient(r_session, "planner", cid, timeout_s=10.0)
        t1 = time.time()
        res = plan_both_ways(rec, net, codec, split, client)
        link_wall = time.time() - t1
    finally:
        stop.set()
        th.join(10)
        server.close()
        r_session.close()
        s_session.close()
    n = len(res["same_path"])
    off, lk = np.array(res["offline_success"]), np.array(res["link_success"])
    cost = {k: float(np.nanmean(np.where(np.array(res[f"{k}_success"]), res[f"{k}_cost"], np.nan)))
            for k in ("offline", "link")}
    ok = int(off.sum()) == int(lk.sum())
    st = client.stats
    rows = [(f"{'PASS' if ok else 'FAIL'}: round-trip success equals offline success ({args.split}, {n} problems, "
             f"Z={codec.z})", f"over the link {100 * lk.mean():.1f}%, offline {100 * off.mean():.1f}% "
             f"(the sweep's figure, one batch of the whole split: {100 * m[f'success_{args.split}']:.1f}%, "
             f"{'in the same loop' if rec.scored_in_loop(m) else 'in another loop'}); "
             f"cost/expert {cost['link']:.3f} vs {cost['offline']:.3f}; the same path for {sum(res['same_path'])}/{n}"),
            ("link per problem: requests / bytes robot->server / bytes server->robot / wall ms (loopback)",
             f"{st['frames_out'] / n:.1f} / {st['bytes_out'] / n:.0f} / {st['bytes_in'] / n:.0f} / "
             f"{1000 * link_wall / n:.1f} (of which the offline half too); resends {st['resends']}, "
             f"server errors {dict(server.errors) or 0}")]
    for what, fig in rows:
        print(f"{what}: {fig}")
    record("mpnet_roundtrip", "python -m tasknet_edge.benchmarks.mpnet_roundtrip " + shlex.join(
        sys.argv[1:] if argv is None else argv), rows, out_dir=args.figures or DEFAULT_DIR,
        extra={"run": str(args.run), "split": args.split, "problems": n, "link_stats": dict(st),
               "server_stats": dict(server.stats), "loop": rec.loop_kwargs, "plan_dropout": rec.plan_dropout,
               "cpu_seconds_this_run": time.process_time() - c0, "wall_seconds_this_run": time.time() - t0,
               "load_average_end": list(os.getloadavg())})
    return 0


if __name__ == "__main__":
    sys.exit(main())
