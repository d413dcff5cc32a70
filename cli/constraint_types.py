"""Click option types for deployment constraints (``64kbit/s``, ``10/s``, ``20ms``, ``6MiB``, ``30m``): each
wraps one parser of :mod:`tasknet_edge.deploy_plan.constraints`, so a bad value is one line and exit 2
before anything runs."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from tasknet_edge.deploy_plan import constraints as cons
from tasknet_edge.errors import UserError
from tasknet_edge.link.emulator import parse_link


class Parsed(click.ParamType):
    """A value read by ``parser`` (which raises a UserError saying what is valid)."""

    def __init__(self, name: str, parser: Callable[[str], Any]):
        self.name, self.parser = name, parser

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if not isinstance(value, str):
            return value
        try:
            return self.parser(value)
        except UserError as e:
            self.fail(str(e), param, ctx)


LINK = Parsed("RATE", parse_link)
MESSAGE_RATE = Parsed("N/s", cons.parse_rate)
MILLISECONDS = Parsed("MS", cons.parse_ms)
SIZE = Parsed("SIZE", cons.parse_size)
DURATION = Parsed("DURATION", cons.parse_duration)
DROP = Parsed("POINTS", cons.parse_drop)
BLOCK = Parsed("N", cons.parse_block)
