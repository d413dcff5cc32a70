"""``tasknet serve`` and ``tasknet robot``: the two ends of the link.

Both are thin wrappers: their options and logic live in :mod:`tasknet_edge.link.server` and
:mod:`tasknet_edge.link.robot`, which run without click (``python -m ...``) on a robot, so the
arguments pass through unparsed and ``--help`` is theirs.  A planning run (mpnet2d) goes to
:mod:`tasknet_edge.link.plan_cli` instead (``tasknet serve RUN --help`` shows its options).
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
    """Serve an export over Zenoh: decode robots' bytes in batches, answer each; a planning run: propose waypoints
    (see tasknet serve --help, tasknet serve RUN --help)."""
    from tasknet_edge.link.plan_cli import planning_run_arg, serve_main

    if planning_run_arg(list(args)):
        sys.exit(serve_main(list(args)))
    from tasknet_edge.link.server import main

    sys.exit(main(list(args)))


@top
@click.command("robot", context_settings=_PASS, add_help_option=False)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def robot(args: tuple[str, ...]) -> None:
    """Replay inputs through the robot model, send them to a server, report accuracy, bytes, latency; a planning
    run: plan a split's problems over the link (tasknet robot RUN --help)."""
    from tasknet_edge.link.plan_cli import planning_run_arg, robot_main

    if planning_run_arg(list(args)):
        sys.exit(robot_main(list(args)))
    from tasknet_edge.link.robot import main

    sys.exit(main(list(args)))
