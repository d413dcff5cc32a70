"""Bytes per message on the wire, as the feasibility test counts them: a message sent as it is, in a
single-message frame (Z bytes + the 4-byte header), or -- for a categorical message whose int8 frame does not
fit the link -- entropy-coded in blocks of B messages (one block frame per B messages: the link's range
coder, :func:`tasknet_edge.codec.message.code_block`, in :func:`tasknet_edge.link.frame.encode_block`).
Entropy coding is used only where int8 frames do not fit: a block makes each message wait for B - 1 others.

Before training the coded size is an ESTIMATE under a uniform prior: 8 bits a byte, plus the coder's last
32-bit word and the block's framing, shared by B (the coded block of a trained codec is smaller unless its
prior table is poor; the measured size then decides).  After training it is measured: the point's
validation messages coded in blocks of B under its own prior table, exactly as the robot sends them
(:func:`tasknet_edge.bench.wire_bytes.frames_for`), and decoded again.  A scalar message is never coded
(its bytes are not symbols of a learned code book).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tasknet_edge.codec.message import kind
from tasknet_edge.deploy_plan.constraints import Constraints

CODER_TAIL_BYTES = 4  # the range coder's final 32-bit word, at most (code_block drops its zero bytes)


def entropy_coded(message: str) -> bool:
    """Whether a message kind's bytes may be entropy-coded: each names one of a learned code book's codes,
    whose frequencies the prior table holds (a scalar byte is a quantized value: sent as it is)."""
    return kind(message).learned_codes


def int8_bytes(z: int) -> int:
    """Z bytes in a single-message frame."""
    from tasknet_edge.link.frame import HEADER_BYTES

    return z + HEADER_BYTES


def entropy_estimate(z: int, message: str, block: int) -> float | None:
    """Bytes per message of a block of ``block`` messages coded under a uniform prior (None: a scalar
    message, never entropy-coded)."""
    from tasknet_edge.link.frame import overhead_bytes

    if not entropy_coded(message):
        return None
    return (overhead_bytes(block, z, block=True) + z * block + CODER_TAIL_BYTES) / block


def wire(z: int, message: str, c: Constraints, entropy_bytes: float | None = None,
         source: str = "estimate") -> dict[str, Any]:
    """The encoding a candidate is sent with under ``c`` and its bytes per message: int8 frames when they
    fit the link, else entropy-coded blocks (categorical only) of ``entropy_bytes`` (the uniform-prior
    estimate unless given; ``source``: "estimate" or "measured")."""
    int8 = int8_bytes(z)
    coded = entropy_bytes if entropy_bytes is not None else entropy_estimate(z, message, c.block)
    use_entropy = not c.link_fits(int8) and coded is not None
    return {"int8_bytes": int8, "entropy_bytes": coded, "entropy_source": None if coded is None else source,
            "block": c.block, "encoding": "entropy" if use_entropy else "int8",
            "wire_bytes": coded if use_entropy else int8}


def bytes_text(row: dict[str, Any]) -> str:
    """'5 B int8' or '~2.3 B entropy-coded in blocks of 32, measured on validation'."""
    if row.get("encoding", "int8") == "int8":
        return f"{row['message_bytes']} B int8"
    how = "measured on validation" if row["entropy_source"] == "measured" else "estimate, uniform prior"
    return f"~{row['wire_bytes']:.2f} B entropy-coded in blocks of {row['block']}, {how}"


def measure(run_dir: str | Path, block: int, home: Path | None = None) -> dict[str, Any]:
    """Bytes per message of a trained categorical point's validation messages (the whole split), coded in
    blocks of ``block`` under its prior table and framed as the link frames them; every frame decodes back
    to the messages."""
    import numpy as np

    from tasknet_edge.bench.wire_bytes import frames_for, messages_of, split_messages
    from tasknet_edge.codec import message as msg
    from tasknet_edge.codec.codec import message_counts
    from tasknet_edge.errors import UserError
    from tasknet_edge.link import frame
    from tasknet_edge.store.runs import load_run

    run = load_run(run_dir, home=home)
    table = run.prior_table if run.prior_table is not None else msg.prior_table(
        message_counts(run.robot, run.data.train.x))
    cid = frame.codec_id(run.metrics.get("codec_sha256") or "", "pytorch")
    q = split_messages(run, run.data.valid)
    frames = frames_for(q, payload="entropy", batch=block, table=table, cid=cid)
    if not np.array_equal(messages_of(frames, payload="entropy", z=run.codec.z, table=table, cid=cid), q):
        raise UserError(f"{run_dir}: entropy-coded frames did not decode to the messages sent")
    return {"entropy_bytes": sum(map(len, frames)) / len(q), "messages": len(q), "block": block}
