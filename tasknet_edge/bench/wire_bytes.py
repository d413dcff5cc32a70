"""Bytes per message on the wire for a trained point, counted from real frames (:mod:`tasknet_edge.link.frame`):
its int8 / categorical bytes as they are, or range-coded blocks under the point's prior table
(:func:`tasknet_edge.codec.message.code_block`).  Every frame is parsed and decoded again and must give back the
messages sent; the accuracy is the server side's on the decoded messages.  Used by the entropy benchmark
and by ``tasknet bench codecs`` (the entropy-coded points beside JPEG/WebP/PNG).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tasknet_edge.codec import message as msg
from tasknet_edge.errors import UserError


def frames_for(q, *, payload: str, batch: int, table, cid: int) -> list[bytes]:
    """The frames a robot sends for messages ``q`` [N, Z] in batches of ``batch``."""
    from tasknet_edge.link import frame

    out = []
    for seq, i in enumerate(range(0, len(q), batch)):
        part = q[i:i + batch]
        if payload == "entropy":
            out.append(frame.encode_block(cid, seq * batch, len(part), msg.code_block(part, table)))
        else:
            out.append(frame.encode(cid, seq * batch, [msg.to_bytes(m) for m in part]))
    return out


def messages_of(frames: list[bytes], *, payload: str, z: int, table, cid: int):
    """Parse and decode frames back to int8 messages [N, Z] (what the server does with them)."""
    import numpy as np

    from tasknet_edge.link import frame

    parts = []
    for data in frames:
        f = frame.decode(data, codec=cid)
        if payload == "entropy":
            parts.append(msg.decode_block(f.payloads[0], f.count, table))
        else:
            parts.append(np.stack([msg.from_bytes(p, z)[0] for p in f.payloads]))
    return np.concatenate(parts)


def split_messages(run, part):
    """The int8 messages [N, Z] a loaded point's robot side sends for the inputs of a data split."""
    import numpy as np
    import torch

    from tasknet_edge.codec.codec import to_message

    with torch.no_grad():
        return np.concatenate([to_message(run.robot(torch.from_numpy(np.asarray(part.x[i:i + 1000]))),
                                          run.codec.message).numpy() for i in range(0, len(part.x), 1000)])


def measure_point(run_dir: Path, batches: list[int], home: Path | None = None,
                  uncompressed: dict[str, dict[str, float]] | None = None, limit: int | None = None) -> dict[str, Any]:
    """Accuracy and frame bytes per message of one point, valid and test, for each payload and batch size
    (``uncompressed``: f's accuracies by task-model hash and slice, filled as task models are met), on the
    first ``limit`` inputs of each split (None: all)."""
    import numpy as np
    import torch

    from tasknet_edge.codec.codec import message_counts
    from tasknet_edge.link import frame
    from tasknet_edge.store.runs import load_run

    run = load_run(run_dir, home=home)
    table = run.prior_table if run.prior_table is not None else msg.prior_table(
        message_counts(run.robot, run.data.train.x))
    cid = frame.codec_id(run.metrics.get("codec_sha256") or "", "pytorch")
    res: dict[str, Any] = {"run": str(run_dir), "recipe": run.recipe.name,
                           "scheme": run.config.get("scheme"), "cut": run.config.get("cut"), "z": run.codec.z,
                           "message": run.codec.message,
                           "rate_weight": run.metrics.get("rate_weight", 0.0), "epochs": run.metrics.get("epochs"),
                           "limit": limit, "splits": {}}
    for split in ("valid", "test"):
        part = getattr(run.data, split).head(limit)
        q = split_messages(run, part)
        sizes: dict[str, dict[str, float]] = {"int8": {}, "entropy": {}}
        decoded_ok = True
        for payload in ("int8", "entropy"):
            for b in batches:
                frames = frames_for(q, payload=payload, batch=b, table=table, cid=cid)
                back = messages_of(frames, payload=payload, z=run.codec.z, table=table, cid=cid)
                decoded_ok &= bool(np.array_equal(back, q))
                sizes[payload][str(b)] = sum(map(len, frames)) / len(q)
        if not decoded_ok:
            raise UserError(f"{run_dir}: frames did not decode to the messages sent")
        with torch.no_grad():
            out = np.concatenate([run.server(torch.from_numpy(back[i:i + 1000])).numpy()
                                  for i in range(0, len(back), 1000)])
        res["splits"][split] = {"accuracy": float(np.mean(out.argmax(1) == np.asarray(part.y))),
                                "bytes_per_message": sizes, "roundtrip_exact": decoded_ok,
                                "ideal_bits_per_message": float(msg.message_bits(q, table).mean()),
                                "messages": len(q)}
    cache = uncompressed if uncompressed is not None else {}
    task_key = f"{(run.manifest.get('inputs') or {}).get('task_model')}:{limit}"
    if task_key not in cache:
        cache[task_key] = _uncompressed(run, limit)
    res["uncompressed"] = cache[task_key]
    return res


def _uncompressed(run, limit: int | None) -> dict[str, float]:
    """f's own accuracy on the valid and test splits (their first ``limit`` inputs)."""
    import numpy as np
    import torch

    accs = {}
    for split in ("valid", "test"):
        part = getattr(run.data, split).head(limit)
        with torch.no_grad():
            out = np.concatenate([run.task_model(torch.from_numpy(np.asarray(part.x[i:i + 1000]))).numpy()
                                  for i in range(0, len(part.x), 1000)])
        accs[split] = float(np.mean(out.argmax(1) == np.asarray(part.y)))
    return accs
