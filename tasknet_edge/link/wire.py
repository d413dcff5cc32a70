"""The ``wire`` phase of ``tasknet bench link``: one robot through a loopback relay that counts the TCP
stream's bytes, so Zenoh's own framing around the link's frames is measured (TCP/IP headers are not seen)."""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

from tasknet_edge.link.client import RobotLink
from tasknet_edge.link.transport import open_session


class CountingProxy:
    """A loopback TCP relay that counts the bytes of each direction: what Zenoh itself puts on the stream
    (its framing around ours; TCP/IP headers are not seen from here)."""

    def __init__(self, target_port: int):
        self.counts = {"up": 0, "down": 0}
        self.target = target_port
        self._listen = socket.create_server(("127.0.0.1", 0))
        self._listen.settimeout(60)
        self.port = int(self._listen.getsockname()[1])
        self._socks: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        try:
            near, _ = self._listen.accept()
            far = socket.create_connection(("127.0.0.1", self.target), timeout=10)
        except OSError:
            return
        self._socks += [near, far]
        for a, b, k in ((near, far, "up"), (far, near, "down")):
            threading.Thread(target=self._pipe, args=(a, b, k), daemon=True).start()

    def _pipe(self, a: socket.socket, b: socket.socket, direction: str) -> None:
        try:
            while data := a.recv(65536):
                self.counts[direction] += len(data)
                b.sendall(data)
        except OSError:
            pass

    def close(self) -> None:
        for s in (self._listen, *self._socks):
            s.close()


def wire_phase(endpoint: str, codec: int, payloads: list[bytes], batch: int, n: int = 2000) -> list[dict[str, Any]]:
    """Bytes per message on the TCP stream (Zenoh's framing included) for one robot, unbatched and batched."""
    proxy = CountingProxy(int(endpoint.rsplit(":", 1)[1]))
    session = open_session(connect=(f"tcp/127.0.0.1:{proxy.port}",))
    out = []
    try:
        for b in (1, batch):
            rl = RobotLink(session, f"wire{b}", codec, window=32, batch=b)
            time.sleep(0.5)  # declarations and keep-alives settle before counting
            up0, down0 = proxy.counts["up"], proxy.counts["down"]
            got, i, deadline = 0, 0, time.perf_counter() + 60
            while got < n and time.perf_counter() < deadline:
                while i < n and rl.can_submit():
                    rl.submit(payloads[i % len(payloads)], i)
                    i += 1
                got += len(rl.poll())
                time.sleep(0.0005)
            time.sleep(0.3)
            st = rl.stats
            out.append({"phase": f"wire-batch{b}", "messages": got, "resent": st.resent,
                        "frame_bytes_per_message_up": st.bytes_sent / n,
                        "tcp_stream_bytes_per_message_up": (proxy.counts["up"] - up0) / n,
                        "frame_bytes_per_message_down": st.result_bytes_received / n,
                        "tcp_stream_bytes_per_message_down": (proxy.counts["down"] - down0) / n})
            rl.close()
    finally:
        session.close()
        proxy.close()
    return out
