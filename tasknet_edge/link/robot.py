"""The robot: replay inputs through the exported robot model, send the bytes, receive the server's answers,
and report end-to-end accuracy, bytes on the wire and latency.

It runs in the robot venv (Python 3.11, numpy, tflite-runtime, eclipse-zenoh; no torch, TensorFlow,
ONNX or click): ``python -m tasknet_edge.link.robot RUN_DIR --data inputs.npz``.  ``tasknet robot``
is the same program; in the training environment it can also replay the run's own data split
(``--split test``), which needs the recipe's data loaders.  Every loop is bounded by ``--timeout``.

``--payload entropy`` codes the messages of each frame it sends (up to ``--batch`` of them) as one
range-coded block under the export's ``prior.json`` (verified against the export manifest; the coder is
``constriction``, numpy-only); the server must run with ``--payload entropy`` too.

Exit codes: 0 every input answered and no result looked forged; 1 inputs unanswered at ``--timeout``;
2 bad input (one error line); 3 results were rejected or contradicted each other (on another key,
unauthenticated, for messages never sent, or two different answers to one message): someone else is
answering, so without a tag key or TLS the answers counted may be forged.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.codec.message import PAYLOADS
from tasknet_edge.data.input_files import (
    check_input_range,
    check_input_values,
    check_npz,
    is_hidden,
    open_regular,
    read_image,
    scale_pixels,
)
from tasknet_edge.errors import UserError
from tasknet_edge.link import ArgParser, frame
from tasknet_edge.link.emulator import EmulatedLink, parse_link
from tasknet_edge.link.transport import (
    DEFAULT_ENDPOINT,
    TlsFiles,
    add_tls_arguments,
    check_endpoint,
    check_robot_id,
)
from tasknet_edge.store.artifacts import write_json


def load_inputs(data: str | None, split: str, run_dir: str, limit: int | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Inputs (N, ...) and labels (or None): from an .npz with ``x`` (and ``y``), an image folder, else
    the run's split."""
    if data is not None and Path(data).is_dir():
        x, y = _image_folder(Path(data), _export_classes(run_dir))
    elif data is not None:
        p = Path(data)
        if not p.exists():
            raise UserError(f"--data {data!r} does not exist; give an .npz with arrays x (and y)")
        try:
            with open_regular(p, "--data") as raw:
                check_npz(raw, f"--data {data!r}")
                with np.load(raw, allow_pickle=False) as f:
                    if "x" not in f.files:
                        raise UserError(f"--data {data!r} has no array 'x' (has: {', '.join(f.files) or 'none'})")
                    x, y = f["x"], (f["y"] if "y" in f.files else None)
        except (OSError, ValueError) as e:
            raise UserError(f"cannot read --data {data!r} as .npz: {str(e)[:120]}") from None
    else:
        x, y = _run_split(run_dir, split)
    if y is not None and len(y) != len(x):
        raise UserError(f"--data has {len(x)} inputs but {len(y)} labels")
    n = len(x) if limit is None else min(limit, len(x))
    if n < 1:
        raise UserError("no inputs to replay")
    if data is not None:
        check_input_values(x[:n], f"--data {data!r}")
    return x[:n], (None if y is None else y[:n])


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp")


def _export_classes(run_dir: str) -> list[str] | None:
    """The class names of the export, in label order (None: it records none)."""
    from tasknet_edge.link.deploy import find_export, read_json

    try:
        classes = read_json(find_export(run_dir) / "manifest.json", "export manifest").get("config", {}).get("classes")
    except UserError:
        return None
    return [str(c) for c in classes] if isinstance(classes, list) and classes else None


def _image_folder(d: Path, classes: list[str] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Images under ``d`` as camera frames (H, W[, C]): uint8, or floats in [0, 1] when any is 16-bit
    (palette images through their palette, dotfiles skipped); labels when they sit in folders named by
    class index (``d/3/img.png``) or by class name (``d/crater/img.png``: the export's class list, else the
    folder names sorted, as an image-folder recipe numbers them).  Needs Pillow."""
    try:
        import PIL.Image  # noqa: F401 -- read_image needs it: say so before reading anything
    except ImportError:
        raise UserError("reading an image folder needs Pillow (pip install pillow); or give --data inputs.npz") from None
    found = sorted(f for f in d.rglob("*") if f.suffix.lower() in IMAGE_SUFFIXES)
    files = [f for f in found if not is_hidden(f, d)]
    if len(files) < len(found):
        print(f"note: --data {str(d)!r}: skipped {len(found) - len(files)} hidden files (dotfiles such as macOS "
              f"'._x.png')", file=sys.stderr)
    if not files:
        raise UserError(f"--data {str(d)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    frames = [read_image(f) for f in files]  # 8-bit as uint8 pixels, 16-bit as floats in [0, 1]
    if len({a.shape for a in frames}) != 1:
        raise UserError(f"images under {str(d)!r} differ in size; the robot model takes one size")
    if any(a.dtype != np.uint8 for a in frames):
        frames = [scale_pixels(a) for a in frames]
    names = [f.parent.name for f in files]
    if not all(f.parent != d and f.parent.parent == d for f in files):
        return np.stack(frames), None  # loose images (or nested deeper): no labels to score against
    if all(n.isdigit() for n in names):
        return np.stack(frames), np.array([int(n) for n in names])
    order = classes or sorted(set(names))
    unknown = sorted(set(names) - set(order))
    if unknown:
        raise UserError(f"--data {str(d)!r}: folder {unknown[0]!r} is not a class of this export; valid: "
                        f"{', '.join(order)}")
    return np.stack(frames), np.array([order.index(n) for n in names])


def _run_split(run_dir: str, split: str) -> tuple[np.ndarray, np.ndarray]:
    """The run's own data split, through its recipe (training environment only)."""
    from tasknet_edge.link.deploy import find_export, read_json

    config = read_json(find_export(run_dir) / "manifest.json", "export manifest").get("config", {})
    try:
        from tasknet_edge.recipes import get_recipe
    except ImportError:
        raise UserError("this environment cannot read the run's data split (no training stack); "
                        "give --data inputs.npz with arrays x and y") from None
    recipe = get_recipe(str(config.get("recipe")))
    splits = recipe.load_data((config.get("run_config") or {}).get("data_dir"))
    part = getattr(splits, split)
    return part.x, part.y


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "mean": None, "max": None}
    a = 1e3 * np.asarray(values)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean()),
            "max": float(a.max())}


def _check_options(*, timeout_s: float, rate_hz: float | None, window: int, batch: int,
                   batch_wait_ms: float) -> None:
    if not 0 < timeout_s <= 3600:
        raise UserError(f"--timeout {timeout_s} must be in (0, 3600] seconds")
    if rate_hz is not None and not rate_hz > 0:
        raise UserError(f"--rate {rate_hz} must be > 0 frames per second")
    if not 1 <= window <= 4096 or not 1 <= batch <= frame.MAX_BATCH:
        raise UserError(f"--window must be 1..4096 and --batch 1..{frame.MAX_BATCH}")
    if not 0 <= batch_wait_ms <= 1000:
        raise UserError(f"--batch-wait-ms {batch_wait_ms:g} must be in 0..1000 ms")


@dataclass
class _Replay:
    """What one replay saw: answers by input index and the timings of each message."""

    answers: dict[int, bytes] = field(default_factory=dict)
    latencies: list[float] = field(default_factory=list)
    e2e: list[float] = field(default_factory=list)
    encode_s: list[float] = field(default_factory=list)
    sent: int = 0
    elapsed: float = 0.0


def _replay(rl: Any, enc: Any, x: np.ndarray, rate_hz: float | None, timeout_s: float) -> _Replay:
    """Send every input (paced by ``rate_hz``, windowed by the link) until all are answered or time is up."""
    r = _Replay()
    t0 = time.perf_counter()
    deadline, next_at, i = t0 + timeout_s, t0, 0
    while len(r.answers) < len(x) and (now := time.perf_counter()) < deadline:
        busy = False
        if i < len(x) and rl.can_submit() and (rate_hz is None or now >= next_at):
            captured = time.perf_counter()
            try:
                payload = enc.encode(x[i])
            except ValueError as e:
                raise UserError(f"input {i}: {e}") from None
            r.encode_s.append(time.perf_counter() - captured)
            rl.submit(payload, (i, captured))
            i, next_at, busy = i + 1, max(next_at + 1 / rate_hz, now) if rate_hz else now, True
            r.sent = i
        for d in rl.poll():
            idx, captured = d.context
            r.answers[idx] = d.result
            r.latencies.append(d.latency_s)
            r.e2e.append(time.perf_counter() - captured)
            busy = True
        if not busy:
            time.sleep(0.0005)
    r.elapsed = time.perf_counter() - t0
    return r


def _per_message(total: int, messages: int) -> float | None:
    return total / messages if messages else None


def _link_report(rl: Any, links: list[EmulatedLink], delay_ms: float, loss: float) -> dict[str, Any]:
    st = rl.stats
    return {
        "uplink": {"frames": st.frames_sent, "bytes": st.bytes_sent, "payload_bytes": st.payload_bytes_sent,
                   "messages": st.messages_sent, "resent": st.resent,
                   "payload_bytes_per_message": _per_message(st.payload_bytes_sent, st.messages_sent),
                   "bytes_per_message": _per_message(st.bytes_sent, st.messages_sent),
                   "overhead_bytes_per_message": _per_message(st.bytes_sent - st.payload_bytes_sent,
                                                              st.messages_sent)},
        "downlink": {"bytes": st.result_bytes_received, "duplicate_results": st.duplicate_results,
                     "bad_results": st.bad_results, "wrong_key_results": st.wrong_key_results,
                     "unsolicited_results": st.unsolicited_results, "conflicting_results": st.conflicting_results},
        "suspect_results": rl.suspect_results,
        "emulated_link": ({"rate_bps": links[0].rate_bps, "delay_ms": delay_ms, "loss": loss,
                           "uplink_lost": links[0].lost, "downlink_lost": links[1].lost}
                          if links[0].active else None),
    }


def _classes(answers: dict[int, bytes], n: int, y: np.ndarray | None) -> tuple[list[int | None], int | None]:
    """Per input, the class the server answered (None: unanswered), and how many match ``y``."""
    got = {k: frame.read_class_result(r)[0] for k, r in answers.items()}
    classes = [got.get(k) for k in range(n)]
    correct = None
    if y is not None and answers:
        correct = sum(c == int(y[k]) for k, c in enumerate(classes) if c is not None)
    return classes, correct


def run_robot(run_dir: str, x: np.ndarray, y: np.ndarray | None, *, connect: str = DEFAULT_ENDPOINT,
              robot_id: str | None = None, window: int = 32, batch: int = 1, batch_wait_ms: float = 2.0,
              rate_hz: float | None = None, timeout_s: float = 60.0, tag_key_file: str | None = None,
              link: str | None = None, delay_ms: float = 0.0, loss: float = 0.0, seed: int = 0,
              payload: str = "int8", tls: TlsFiles | None = None,
              say: Callable[[str], None] = print) -> dict[str, Any]:
    """Replay ``x`` through the robot model and the server at ``connect``; returns the report.
    ``payload``: "int8" (Z bytes per message) or "entropy" (each frame's messages as one coded block)."""
    from tasknet_edge.export.runtime import RobotEncoder, interpreter_name
    from tasknet_edge.link.client import RobotLink
    from tasknet_edge.link.deploy import ROBOT_FILE, load_deployment, read_tag_key
    from tasknet_edge.link.transport import open_session

    _check_options(timeout_s=timeout_s, rate_hz=rate_hz, window=window, batch=batch, batch_wait_ms=batch_wait_ms)
    check_endpoint(connect, tls is not None)
    try:
        links = [EmulatedLink(parse_link(link) if link else None, delay_ms / 1e3, loss, seed + k) for k in (0, 1)]
    except ValueError as e:
        raise UserError(str(e)) from None
    robot_id = check_robot_id(robot_id or f"robot-{os.getpid()}")
    dep = load_deployment(run_dir, verify=(ROBOT_FILE,), payload=payload)
    tag_key = read_tag_key(tag_key_file)
    try:
        enc = RobotEncoder(dep.robot_model, message=dep.message)
    except ValueError as e:
        raise UserError(f"cannot run {dep.robot_model}: {e}") from None
    check_input_range(x, enc.input_range(), "the inputs")
    if enc.message_size != dep.message_bytes:
        raise UserError(f"{ROBOT_FILE} sends {enc.message_size} B, export.json says {dep.message_bytes}")
    classify = dep.task == "classification"
    session = open_session(connect=(connect,), tls=tls)
    rl = RobotLink(session, robot_id, dep.codec_id, window=window, batch=batch, batch_wait_s=batch_wait_ms / 1e3,
                   tag_key=tag_key, uplink=links[0], downlink=links[1], prior=dep.prior,
                   same_result=same_class if classify else same_values)
    say(f"robot {robot_id}: {len(x)} inputs -> {connect} (codec {dep.codec_id:03x}, Z={dep.message_bytes} B, "
        f"{'entropy-coded' if dep.prior is not None else 'int8'} payloads{', emulated link' if links[0].active else ''})")
    try:
        r = _replay(rl, enc, x, rate_hz, timeout_s)
    finally:
        rl.close()
        session.close()
    classes, correct = _classes(r.answers, len(x), y) if classify else (None, None)
    n = len(r.answers)
    return {
        "robot_id": robot_id, "connect": connect, "codec_id": f"{dep.codec_id:03x}", "export_dir": str(dep.export_dir),
        "payload": dep.payload, "message_bytes": dep.message_bytes,
        "interpreter": interpreter_name(), "inputs": len(x), "sent": r.sent, "answered": n,
        "unanswered": len(x) - n, "timed_out": n < len(x),
        "accuracy": correct / n if correct is not None else None,
        "elapsed_s": r.elapsed, "messages_per_s": n / r.elapsed if r.elapsed else 0.0,
        "latency_ms": _percentiles(r.latencies), "end_to_end_ms": _percentiles(r.e2e),
        "encode_ms": _percentiles(r.encode_s),
        **_link_report(rl, links, delay_ms, loss),
        "tagged": tag_key is not None, "tls": tls is not None, "window": window, "batch": batch, "classes": classes,
    }


def same_class(a: bytes, b: bytes) -> bool:
    """Two classifier results agree on the class (confidence may differ by batch composition)."""
    return a[:2] == b[:2]


def same_values(a: bytes, b: bytes) -> bool:
    """Two float16 task outputs agree to 1% (a batch of another size may round differently)."""
    if len(a) != len(b) or len(a) % 2:
        return False
    x, y = np.frombuffer(a, np.float16).astype(np.float32), np.frombuffer(b, np.float16).astype(np.float32)
    return bool(np.allclose(x, y, rtol=1e-2, atol=1e-3, equal_nan=True))


def suspect_line(r: dict[str, Any]) -> str | None:
    """The one error line of a run whose results were rejected or contradicted each other, else None."""
    d = r["downlink"]
    if not r["suspect_results"]:
        return None
    trust = ("every answer counted was authenticated" if r["tagged"] or r["tls"]
             else "without --tag-key-file or TLS the answers counted may be forged")
    return (f"{r['suspect_results']} results rejected or contradicting ({d['bad_results']} failed their check, "
            f"{d['wrong_key_results']} on another key, {d['unsolicited_results']} for messages never sent, "
            f"{d['conflicting_results']} unlike the answer delivered): someone else is answering; {trust}")


def format_report(r: dict[str, Any]) -> str:
    """The report's headline figures as a few aligned lines."""
    lat, up = r["latency_ms"], r["uplink"]

    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f} ms"

    rows = [("answered", f"{r['answered']}/{r['inputs']} in {r['elapsed_s']:.2f} s ({r['messages_per_s']:.0f} msg/s)"),
            ("accuracy", "-" if r["accuracy"] is None else f"{100 * r['accuracy']:.2f}% (end to end, over the link)"),
            ("latency", f"p50 {ms(lat['p50'])}, p99 {ms(lat['p99'])} (send -> result); encode p50 "
                        f"{ms(r['encode_ms']['p50'])}"),
            ("uplink", f"{up['bytes']} B in {up['frames']} frames for {up['messages']} messages "
                       f"({up['payload_bytes']} B {r['payload']} payload = {up['payload_bytes_per_message'] or 0:.2f} "
                       f"B/msg, {up['overhead_bytes_per_message'] or 0:.2f} B framing/msg, {up['resent']} resent)"),
            ("downlink", f"{r['downlink']['bytes']} B, {r['downlink']['duplicate_results']} duplicate results dropped, "
                         f"{r['suspect_results']} rejected or contradicting")]
    if r["emulated_link"]:
        e = r["emulated_link"]
        rows.append(("EMULATED link", f"{e['rate_bps'] or 'unlimited'} bit/s, {e['delay_ms']:g} ms, loss {e['loss']:g} "
                                      f"(lost {e['uplink_lost']} up, {e['downlink_lost']} down)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def main(argv: list[str] | None = None) -> int:
    p = ArgParser(prog="tasknet robot", description=__doc__.split("\n\n")[0],
                  epilog="exit codes: 0 all answered; 1 unanswered at --timeout; 2 bad input; 3 results rejected or "
                         "contradicting (forged answers suspected)")
    p.add_argument("run_dir", help="a trained run with an export, or an export directory (a planning run: see tasknet robot RUN --help)")
    p.add_argument("--data", default=None, help="inputs to replay: .npz with x (N, C, H, W) and optional labels y, "
                                                "or a folder of images (in class-index subfolders for labels)")
    p.add_argument("--split", default="test", choices=("train", "valid", "test"),
                   help="without --data: the run's own split (training environment only; default test)")
    p.add_argument("--limit", type=int, default=None, help="replay the first N inputs only")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"server endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--robot-id", default=None, help="this robot's name in key expressions (default robot-<pid>)")
    p.add_argument("--window", type=int, default=32, help="messages in flight at most (default 32)")
    p.add_argument("--batch", type=int, default=1, help="messages per frame at most (default 1)")
    p.add_argument("--payload", default="int8", choices=PAYLOADS,
                   help="int8: each message's Z bytes as they are (default); entropy: each frame's messages (up to "
                        "--batch) as one range-coded block under the export's prior.json (the server must run "
                        "--payload entropy too)")
    p.add_argument("--batch-wait-ms", type=float, default=2.0, help="longest wait for a batch to fill (default 2)")
    p.add_argument("--rate", type=float, default=None, help="frames per second (default: as fast as the window allows)")
    p.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds (default 60)")
    p.add_argument("--tag-key-file", default=None,
                   help="tag every frame with this shared key and accept only results tagged with it (a regular "
                        "file of 16-64 bytes; a printable-ASCII key may end with one newline, not part of the key)")
    add_tls_arguments(p)
    p.add_argument("--link", default=None, help="EMULATED link rate, e.g. 2Mbit/s (default: none)")
    p.add_argument("--delay-ms", type=float, default=0.0, help="EMULATED one-way delay (default 0)")
    p.add_argument("--loss", type=float, default=0.0, help="EMULATED loss probability per frame, each way (default 0)")
    p.add_argument("--out", default=None, help="write the report as JSON here")
    a = p.parse_args(argv)
    try:
        if a.limit is not None and a.limit < 1:
            raise UserError(f"--limit {a.limit} must be >= 1")
        x, y = load_inputs(a.data, a.split, a.run_dir, a.limit)
        report = run_robot(a.run_dir, x, y, connect=a.connect, robot_id=a.robot_id, window=a.window, batch=a.batch,
                           batch_wait_ms=a.batch_wait_ms, rate_hz=a.rate, timeout_s=a.timeout,
                           tag_key_file=a.tag_key_file, link=a.link, delay_ms=a.delay_ms, loss=a.loss,
                           payload=a.payload, tls=TlsFiles.from_options(a.tls_cert, a.tls_key, a.tls_ca))
        print(format_report(report))
        if a.out:
            write_json(Path(a.out), report)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if (line := suspect_line(report)) is not None:
        print(f"error: {line}", file=sys.stderr)
        return 3
    if report["timed_out"]:
        print(f"error: {report['unanswered']} of {report['inputs']} inputs unanswered after {a.timeout:g} s "
              f"(is the server at {a.connect} running this export with --payload {a.payload}?)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
