"""What a deployment must satisfy, read once from the user's strings: the link's rate (``64kbit/s``), the
message rate the robot needs (``10/s``), the robot's latency budget (``20`` or ``20ms``), the on-chip
parameter budget (``6MiB``), the accuracy allowed to drop below f (points, on the validation split) and the
time the search may take (``30m``).

Torch- and numpy-free: the CLI builds its option types from these parsers at start-up.  Each parser raises a
:class:`~tasknet_edge.errors.UserError` that says what was wrong and what is valid.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from typing import Any

from tasknet_edge.check.facts import BUDGET_RULE, DEFAULT_ON_CHIP_BUDGET_BYTES, MIB, valid_budget_bytes
from tasknet_edge.errors import UserError
from tasknet_edge.link.emulator import parse_link

_NUMBER = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"
_RATE = re.compile(rf"^\s*{_NUMBER}\s*(/s|hz|msg/s)?\s*$", re.IGNORECASE)
_SIZE = re.compile(rf"^\s*{_NUMBER}\s*(B|KiB|MiB|kB|MB)\s*$")
_SIZE_UNITS = {"B": 1, "KiB": 1024, "MiB": MIB, "kB": 1000, "MB": 1000**2}
_DURATION = re.compile(r"^\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*(?:(\d+(?:\.\d+)?)s)?\s*$")
_MS = re.compile(rf"^\s*{_NUMBER}\s*(ms)?\s*$")
MAX_RATE_HZ = 1e6  # a message every microsecond: beyond any robot's control loop
MAX_DURATION_S = 7 * 24 * 3600.0
MAX_DROP_POINTS = 100.0
MAX_BLOCK = 256  # messages in one frame: tasknet_edge.link.frame.MAX_BATCH (that module imports numpy)
DEFAULT_BLOCK = 32  # an entropy-coded block's 7 B of framing and coder tail shared by 32 messages


def parse_rate(text: str) -> float:
    """``'10/s'`` (or ``10Hz``, ``10msg/s``, a bare ``10``) -> messages per second."""
    m = _RATE.match(str(text))
    value = float(m.group(1)) if m else float("nan")
    if not m or not (0 < value <= MAX_RATE_HZ):
        raise UserError(f"cannot read message rate {text!r}: give messages per second in (0, {MAX_RATE_HZ:g}], "
                        f"e.g. 10/s or 10Hz")
    return value


def parse_size(text: str) -> int:
    """``'6MiB'`` (B, KiB, MiB, kB, MB) -> bytes, within the on-chip rule of the emulated compiler."""
    m = _SIZE.match(str(text))
    nbytes = float(m.group(1)) * _SIZE_UNITS[m.group(2)] if m else float("nan")
    if not m or not valid_budget_bytes(nbytes):
        raise UserError(f"cannot read on-chip budget {text!r}: give a size with a unit (B, KiB, MiB, kB, MB), "
                        f"{BUDGET_RULE}, e.g. 6MiB")
    return int(nbytes)


def parse_duration(text: str) -> float:
    """``'30m'``, ``'90s'``, ``'1h30m'`` -> seconds (a unit is required: a bare number is ambiguous)."""
    m = _DURATION.match(str(text))
    parts = [float(g) if g else 0.0 for g in m.groups()] if m and any(m.groups()) else None
    seconds = 3600 * parts[0] + 60 * parts[1] + parts[2] if parts else float("nan")
    if not (0 < seconds <= MAX_DURATION_S):
        raise UserError(f"cannot read time budget {text!r}: give hours, minutes and/or seconds, e.g. 30m, 90s "
                        f"or 1h30m (more than 0, at most 7 days)")
    return seconds


def parse_ms(text: str) -> float:
    """``'20'`` or ``'20ms'`` -> milliseconds (> 0)."""
    m = _MS.match(str(text))
    value = float(m.group(1)) if m else float("nan")
    if not m or not (0 < value < math.inf):
        raise UserError(f"cannot read robot latency budget {text!r}: give milliseconds > 0, e.g. 20 or 20ms")
    return value


def parse_drop(text: str) -> float:
    """``'1'`` -> 1.0: points of the task metric the plan may lose against f on the validation split."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = float("nan")
    if not (0 <= value <= MAX_DROP_POINTS):
        raise UserError(f"cannot read accuracy drop {text!r}: give points in 0..{MAX_DROP_POINTS:g}, e.g. 1 "
                        f"(for a regression recipe: the validation task loss allowed)")
    return value


def parse_block(text: str) -> int:
    """``'32'`` -> 32: messages per entropy-coded block, 1..MAX_BLOCK (one frame carries at most that many)."""
    try:
        value = int(str(text).strip())
    except ValueError:
        value = 0
    if not 1 <= value <= MAX_BLOCK:
        raise UserError(f"cannot read block size {text!r}: give a whole number of messages per entropy-coded "
                        f"block in 1..{MAX_BLOCK}, e.g. {DEFAULT_BLOCK}")
    return value


def format_rate(bps: float) -> str:
    """64000 -> '64 kbit/s', 198.792 -> '198.8 bit/s' (entropy-coded bytes per message are fractional)."""
    for div, unit in ((1e9, "Gbit/s"), (1e6, "Mbit/s"), (1e3, "kbit/s")):
        if bps >= div:
            return f"{bps / div:.4g} {unit}"
    return f"{bps:.4g} bit/s"


@dataclass(frozen=True)
class Constraints:
    """A deployment's constraints.  ``max_drop``: points below f's validation accuracy (a classifier), or
    the validation task loss allowed (a regression recipe, whose f scores 0 against itself)."""

    link_bps: float
    rate_hz: float
    robot_ms: float | None = None
    max_drop: float = 1.0
    on_chip_bytes: int = DEFAULT_ON_CHIP_BUDGET_BYTES
    budget_s: float | None = None
    block: int = DEFAULT_BLOCK  # messages per entropy-coded block, when a categorical message is sent so

    @classmethod
    def parse(cls, link: str, rate: str, robot_ms: str | None = None, max_drop: str = "1",
              on_chip: str | None = None, budget: str | None = None) -> Constraints:
        return cls(parse_link(link), parse_rate(rate), None if robot_ms is None else parse_ms(robot_ms),
                   parse_drop(max_drop), DEFAULT_ON_CHIP_BUDGET_BYTES if on_chip is None else parse_size(on_chip),
                   None if budget is None else parse_duration(budget))

    def wire_bps(self, message_bytes: float) -> float:
        """Bits per second the robot sends at its message rate."""
        return 8.0 * message_bytes * self.rate_hz

    def link_fits(self, message_bytes: float) -> bool:
        return self.wire_bps(message_bytes) <= self.link_bps

    def spare(self, message_bytes: float) -> float:
        """Share of the link left unused (negative: over the link's rate)."""
        return 1.0 - self.wire_bps(message_bytes) / self.link_bps

    def max_message_bytes(self) -> int:
        """The largest framed message that fits the link at the message rate."""
        return int(self.link_bps / (8.0 * self.rate_hz))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
