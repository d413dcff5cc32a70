"""An EMULATED radio link for benchmarks: a bandwidth, a one-way delay and a random loss rate.

It sits inside the robot process, between the robot's frames and Zenoh on loopback: a frame leaves
when the emulated link has serialised it (``8 * bytes / rate`` after the link is free) plus the delay,
or never (loss).  Results from the server pass through a second instance the other way.  Only frame
bytes count (no Zenoh/TCP/IP/radio overhead); figures measured through it are emulation, not radio.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import re
from dataclasses import dataclass, field
from typing import Any

from tasknet_edge.errors import UserError

_LINK = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([A-Za-z]?)(bit/s|bps)?\s*$")
_PREFIX = {"": 1.0, "k": 1e3, "m": 1e6, "g": 1e9}
LINK_UNITS = ("bit/s", "kbit/s", "Mbit/s", "Gbit/s", "bps", "kbps", "Mbps", "Gbps")


def parse_link(text: str | float | int) -> float:
    """``'2Mbit/s'`` -> 2e6 bits per second.  Units: bit/s, kbit/s, Mbit/s, Gbit/s (or bps, kbps, Mbps,
    Gbps); the k/M/G prefix is case-insensitive, the unit is not (``MBps`` would be bytes: refused).
    A bare number is bits per second."""
    if isinstance(text, int | float):
        value, mult = float(text), 1.0
    else:
        m = _LINK.match(str(text))
        prefix = m.group(2).lower() if m else None
        if not m or prefix not in _PREFIX or (m.group(2) and not m.group(3)):
            raise UserError(f"cannot read link rate {text!r}: give a number with a unit, one of "
                            f"{', '.join(LINK_UNITS)} (e.g. 2Mbit/s)")
        value, mult = float(m.group(1)), _PREFIX[prefix]
    bps = value * mult
    if not math.isfinite(bps) or bps <= 0:
        raise UserError(f"link rate {text!r} must be a positive number of bits per second")
    return bps


@dataclass
class EmulatedLink:
    """One direction of an emulated link.  ``rate_bps`` None: unlimited bandwidth."""

    rate_bps: float | None = None
    delay_s: float = 0.0
    loss: float = 0.0
    seed: int = 0
    _free_at: float = 0.0
    _queue: list[tuple[float, int, Any]] = field(default_factory=list)
    _order: itertools.count = field(default_factory=itertools.count)
    _rng: random.Random = field(init=False)
    sent: int = 0
    lost: int = 0

    def __post_init__(self) -> None:
        if self.rate_bps is not None and not self.rate_bps > 0:
            raise ValueError(f"emulated link rate must be > 0 bit/s, got {self.rate_bps}")
        if not 0 <= self.delay_s <= 60:
            raise ValueError(f"emulated delay must be in 0..60 s, got {self.delay_s}")
        if not 0 <= self.loss < 1:
            raise ValueError(f"emulated loss must be in [0, 1), got {self.loss}")
        self._rng = random.Random(self.seed)

    @property
    def active(self) -> bool:
        return self.rate_bps is not None or self.delay_s > 0 or self.loss > 0

    def push(self, now: float, data: bytes, item: Any) -> None:
        """Offer ``item`` (``data`` is what it costs on the link) at time ``now``."""
        self.sent += 1
        if self.rate_bps is not None:
            self._free_at = max(now, self._free_at) + 8 * len(data) / self.rate_bps
            leave = self._free_at
        else:
            leave = now
        if self.loss and self._rng.random() < self.loss:
            self.lost += 1
            return
        heapq.heappush(self._queue, (leave + self.delay_s, next(self._order), item))

    def due(self, now: float) -> list[Any]:
        """Items that have arrived at the other end by ``now``, in arrival order."""
        out = []
        while self._queue and self._queue[0][0] <= now:
            out.append(heapq.heappop(self._queue)[2])
        return out

    def backlog_s(self, now: float) -> float:
        """How long the link is busy serialising what it already has."""
        return max(0.0, self._free_at - now)
