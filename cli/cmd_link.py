"""``tasknet serve`` and ``tasknet robot``: the two ends of the link.

Both are thin wrappers: their options and logic live in :mod:`tasknet_edge.link.server` and
:mod:`tasknet_edge.link.robot`, which run without click (``python -m ...``) on a robot, so the
arguments pass through unparsed and ``--help`` is theirs.
"""

from __future__ import annotations

import sys

import click
from tasknet_edge.cli.main import top

_PASS = {"ignore_unknown_options": True, "allow_extra_args": True, "help_option_names": []}


@top
@click.command("serve", context_settings=_PASS, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def serve(args: tuple[str, ...]) -> None:
    """Serve an export over Zenoh: decode robots' bytes in batches, answer each (see tasknet serve --help)."""
    from tasknet_edge.link.server import main

    sys.exit(main(list(args)))


@top
@click.command("robot", context_settings=_PASS, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def robot(args: tuple[str, ...]) -> None:
    """Replay inputs through the robot model, send them to a server, report accuracy, bytes, latency."""
    from tasknet_edge.link.robot import main

    sys.exit(main(list(args)))
