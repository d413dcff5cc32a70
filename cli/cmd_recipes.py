"""``tasknet recipes``."""

from __future__ import annotations

import click
from tasknet_edge.cli.main import top


@top
@click.command("recipes")
def recipes_cmd() -> None:
    """List the recipes (the paper's experiments) with one line each."""
    from tasknet_edge.recipes import RECIPES

    width = max(len(n) for n in RECIPES)
    for name, r in RECIPES.items():
        click.echo(f"{name:<{width}}  {r.summary}")
