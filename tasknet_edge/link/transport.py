"""Zenoh sessions for the link, configured the one way this project allows: explicit TCP (or TLS)
endpoints, no multicast scouting, no gossip, bounded receive sizes.

A robot publishes its frames on ``tasknet/<robot>/<epoch>/in`` and subscribes to ``.../out``; the server
subscribes to ``tasknet/*/*/in`` and answers on the matching ``out`` key.  ``epoch`` is drawn fresh each
time a robot starts, so results meant for an earlier run of the same robot never reach the new one.
Zenoh delivers a put on a key *with* wildcards (``tasknet/*/*/out``) to every subscriber it intersects,
so both ends accept a sample only on a concrete key (:func:`parse_in_key`, the robot compares its own
``out`` key): the server never answers on a wildcard key, and a wildcard result reaches no robot.

``tls/HOST:PORT`` endpoints with :class:`TlsFiles` give Zenoh's TLS transport with mutual
authentication: each end proves itself with a certificate signed by the deployment's CA, so a peer
without one cannot connect, read or forge frames (the shared-key tag only authenticates frames).
Zenoh is imported only when a session is opened (the frame format and the emulator work without it).
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import stat
from dataclasses import dataclass
from typing import Any

from tasknet_edge.errors import UserError
from tasknet_edge.link.frame import MAX_FRAME

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
SERVER_KEYS = "tasknet/*/*/in"
_ENDPOINT = re.compile(r"^(tcp|tls)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")
_ROBOT_ID = re.compile(r"^[A-Za-z0-9_\-]{1,32}$")
# robot id and epoch chunks hold no '*', '$' or '/', so a key that matches is never a wildcard
_IN_KEY = re.compile(r"^tasknet/([A-Za-z0-9_\-]{1,32})/([A-Za-z0-9_\-]{1,32})/in\Z")
MAX_PEM_BYTES = 1 << 20  # a certificate chain or a private key is a few KiB


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for Zenoh's TLS transport with mutual authentication: this end's certificate and private
    key, and the CA that signed every peer's certificate (both ends present one and check the other's)."""

    cert: str
    key: str
    ca: str

    @classmethod
    def from_options(cls, cert: str | None, key: str | None, ca: str | None) -> TlsFiles | None:
        """None when no option is given; all three checked regular, readable files of at most 1 MiB, else
        a UserError."""
        given = {"--tls-cert": cert, "--tls-key": key, "--tls-ca": ca}
        if not any(given.values()):
            return None
        missing = [k for k, v in given.items() if not v]
        if missing:
            raise UserError(f"TLS needs --tls-cert, --tls-key and --tls-ca together (missing {', '.join(missing)})")
        for opt, path in given.items():
            data = read_small_file(path, opt, MAX_PEM_BYTES)  # type: ignore[arg-type]
            want = (b"-----BEGIN ", b"PRIVATE KEY-----") if opt == "--tls-key" else (b"-----BEGIN CERTIFICATE-----",)
            if not all(w in data for w in want):  # else a robot would only time out, connecting for ever
                raise UserError(f"{opt} {path!r} is not a PEM {'private key' if opt == '--tls-key' else 'certificate'}")
        return cls(str(cert), str(key), str(ca))


def add_tls_arguments(p: Any) -> None:
    """``--tls-cert/--tls-key/--tls-ca`` (the same on both ends of the link)."""
    p.add_argument("--tls-cert", default=None, help="mutual TLS: this end's certificate (PEM; with a tls/ endpoint)")
    p.add_argument("--tls-key", default=None, help="mutual TLS: this end's private key (PEM)")
    p.add_argument("--tls-ca", default=None, help="mutual TLS: the CA certificate every peer's certificate is signed by")


def read_small_file(path: str, what: str, max_bytes: int) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``max_bytes``; else a UserError.  Opened
    non-blocking and checked on the open descriptor, so a FIFO or a device is refused at once instead of
    hanging or being read for ever."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise UserError(f"cannot read {what} {path!r}: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{what} {path!r} is not a regular file (a FIFO, device or folder is refused)")
        if st.st_size > max_bytes:
            raise UserError(f"{what} {path!r} is {st.st_size} bytes; at most {max_bytes} are allowed")
        data = os.read(fd, max_bytes + 1)  # bounded even if the file grew after the check
    except OSError as e:
        raise UserError(f"cannot read {what} {path!r}: {e.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise UserError(f"{what} {path!r} holds more than {max_bytes} bytes")
    return data


def check_endpoint(endpoint: str, tls: bool | None = None) -> str:
    """``endpoint`` itself when it reads ``tcp/HOST:PORT`` (or ``tls/HOST:PORT``) with a port in 1..65535;
    else a UserError.  ``tls`` given: the scheme must be ``tls`` exactly when TLS files are."""
    m = _ENDPOINT.match(endpoint.strip())
    if not m or not 1 <= int(m.group(3)) <= 65535:
        raise UserError(f"endpoint {endpoint!r} is not tcp/HOST:PORT (or tls/HOST:PORT) with a port in 1..65535 "
                        f"(e.g. {DEFAULT_ENDPOINT})")
    if tls is not None and (m.group(1) == "tls") != tls:
        raise UserError(f"endpoint {endpoint!r}: " + ("with --tls-cert/--tls-key/--tls-ca give a tls/HOST:PORT endpoint"
                                                      if tls else "a tls/ endpoint needs --tls-cert, --tls-key and "
                                                                  "--tls-ca"))
    return endpoint.strip()


def is_loopback(endpoint: str) -> bool:
    """True for ``tcp/127.x.y.z:PORT``, ``tcp/[::1]:PORT`` and ``tcp/localhost:PORT`` (and their ``tls/``)."""
    host = _ENDPOINT.match(check_endpoint(endpoint)).group(2).strip("[]")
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


def parse_in_key(key: str) -> tuple[str, str] | None:
    """(robot id, epoch) of a concrete ``tasknet/<robot>/<epoch>/in`` key; None for anything else, and for
    any key with a wildcard chunk (``*``, ``**``, ``$*``), which would reach every robot it matches."""
    m = _IN_KEY.match(key)
    return (m.group(1), m.group(2)) if m else None


def reply_key(in_key: str) -> str:
    """The result key that answers frames received on ``in_key``."""
    return in_key[:-len("in")] + "out"


def robot_of(key: str) -> str:
    """The ``<robot>/<epoch>`` part of a link key (for logs and per-robot limits)."""
    parts = key.split("/")
    return "/".join(parts[1:3]) if len(parts) == 4 else key


def config(*, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (), tls: TlsFiles | None = None) -> Any:
    """A peer-mode ``zenoh.Config`` on exactly these endpoints, never scouting for others; with ``tls``,
    mutual TLS on ``tls/`` endpoints (this end's certificate both when it listens and when it connects)."""
    import zenoh

    for ep in (*listen, *connect):
        check_endpoint(ep, tls is not None)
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
    if tls is not None:
        for k, v in (("root_ca_certificate", tls.ca), ("listen_private_key", tls.key),
                     ("listen_certificate", tls.cert), ("connect_private_key", tls.key),
                     ("connect_certificate", tls.cert)):
            c.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
        c.insert_json5("transport/link/tls/enable_mtls", "true")  # the listener asks every peer for its certificate
    return c


def open_session(*, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (), tls: TlsFiles | None = None) -> Any:
    """An open Zenoh session (see :func:`config`); a missing zenoh package is a UserError."""
    try:
        import zenoh
    except ImportError:
        raise UserError("the link needs the Zenoh transport: pip install eclipse-zenoh==1.10.2") from None
    try:
        return zenoh.open(config(listen=listen, connect=connect, tls=tls))
    except zenoh.ZError as e:
        raise UserError(f"cannot open a Zenoh session on {', '.join((*listen, *connect))}: "
                        f"{str(e).splitlines()[0][:200]}") from None
