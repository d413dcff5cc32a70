"""Zenoh sessions for the link, configured the one way this project allows: explicit TCP endpoints, no
multicast scouting, no gossip, bounded receive sizes.

A robot publishes its frames on ``tasknet/<robot>/<epoch>/in`` and subscribes to ``.../out``; the server
subscribes to ``tasknet/*/*/in`` and answers on the matching ``out`` key.  ``epoch`` is drawn fresh each
time a robot starts, so results meant for an earlier run of the same robot never reach the new one.
Zenoh is imported only when a session is opened (the frame format and the emulator work without it).
"""

from __future__ import annotations

import ipaddress
import json
import re
from typing import Any

from tasknet_edge.errors import UserError
from tasknet_edge.link.frame import MAX_FRAME

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
SERVER_KEYS = "tasknet/*/*/in"
_ENDPOINT = re.compile(r"^tcp/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")
_ROBOT_ID = re.compile(r"^[A-Za-z0-9_\-]{1,32}$")


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` itself when it reads ``tcp/HOST:PORT`` with a port in 1..65535; else a UserError."""
    m = _ENDPOINT.match(endpoint.strip())
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise UserError(f"endpoint {endpoint!r} is not tcp/HOST:PORT with a port in 1..65535 "
                        f"(e.g. {DEFAULT_ENDPOINT})")
    return endpoint.strip()


def is_loopback(endpoint: str) -> bool:
    """True for ``tcp/127.x.y.z:PORT``, ``tcp/[::1]:PORT`` and ``tcp/localhost:PORT``."""
    host = _ENDPOINT.match(check_endpoint(endpoint)).group(1).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_robot_id(robot_id: str) -> str:
    """A robot id usable as one key-expression chunk: 1-32 of A-Z a-z 0-9 _ -."""
    if not _ROBOT_ID.match(robot_id):
        raise UserError(f"robot id {robot_id!r} must be 1-32 characters of A-Z, a-z, 0-9, '_' and '-'")
    return robot_id


def robot_key(robot_id: str, epoch: str, direction: str) -> str:
    """The key a robot's frames (``in``) or its results (``out``) travel on."""
    return f"tasknet/{check_robot_id(robot_id)}/{epoch}/{direction}"


def reply_key(in_key: str) -> str:
    """The result key that answers frames received on ``in_key``."""
    return in_key[:-len("in")] + "out"


def robot_of(key: str) -> str:
    """The ``<robot>/<epoch>`` part of a link key (for logs and per-robot limits)."""
    parts = key.split("/")
    return "/".join(parts[1:3]) if len(parts) == 4 else key


def config(*, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> Any:
    """A peer-mode ``zenoh.Config`` on exactly these endpoints, never scouting for others."""
    import zenoh

    for ep in (*listen, *connect):
        check_endpoint(ep)
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")  # it would send to 224.0.0.224
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # a robot keeps trying its server (it may start first, or restart) instead of giving up
    c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5("connect/timeout_ms", "-1")
    c.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}')
    # no Zenoh message bigger than a few frames is ever buffered (default: 1 GiB)
    c.insert_json5("transport/link/rx/max_message_size", str(4 * MAX_FRAME))
    return c


def open_session(*, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> Any:
    """An open Zenoh session (see :func:`config`); a missing zenoh package is a UserError."""
    try:
        import zenoh
    except ImportError:
        raise UserError("the link needs the Zenoh transport: pip install eclipse-zenoh==1.10.2") from None
    try:
        return zenoh.open(config(listen=listen, connect=connect))
    except zenoh.ZError as e:
        raise UserError(f"cannot open a Zenoh session on {', '.join((*listen, *connect))}: "
                        f"{str(e).splitlines()[0][:200]}") from None
