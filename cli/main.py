"""The ``tasknet`` command line: a thin layer over library functions.

Commands live in ``cmd_*.py`` modules beside this one; each imports torch/TensorFlow inside its
body, so ``tasknet --help`` is instant.  A :class:`~tasknet_edge.errors.UserError` anywhere, and any
failure :func:`~tasknet_edge.errors.explain` knows to be expected (full or read-only disk, damaged
compressed data, a numeric blow-up), becomes one line on stderr and exit code 2; anything else is a bug
and keeps its traceback (``TASKNET_DEBUG=1`` keeps it for the expected ones too).
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import sys

import click

from tasknet_edge.errors import explain, one_line


class _Group(click.Group):
    """Turns expected failures into one clean line and exit code 2 (click's own usage errors already exit 2)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except click.UsageError as e:  # a bad option value: one line too, with where to look
            where = f"; see '{e.ctx.command_path} -h'" if e.ctx is not None else ""
            click.echo(f"error: {one_line(e.format_message(), 1000).rstrip('.')}{where}", err=True)
            sys.exit(2)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except Exception as e:
            line = explain(e)
            if line is None or os.environ.get("TASKNET_DEBUG"):
                raise
            click.echo(f"error: {line}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            sys.exit(130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="tasknet-edge")
def main() -> None:
    """tasknet: learn task-relevant codecs around a frozen task network, split it between a robot and a
    server, export the robot side for the Edge TPU, and measure what each choice costs."""


def _register() -> None:
    from tasknet_edge import cli

    for info in sorted(pkgutil.iter_modules(cli.__path__), key=lambda i: i.name):
        if info.name.startswith("cmd_"):
            mod = importlib.import_module(f"tasknet_edge.cli.{info.name}")
            for obj in vars(mod).values():
                if isinstance(obj, click.Command) and getattr(obj, "_tasknet_top", False):
                    main.add_command(obj)


def top(cmd: click.Command) -> click.Command:
    """Mark a click command (or group) defined in a ``cmd_*`` module as a top-level ``tasknet`` command."""
    cmd._tasknet_top = True  # type: ignore[attr-defined]
    return cmd


_register()

if __name__ == "__main__":
    main()
