"""``tasknet recipes`` and ``tasknet recipes show RECIPE``."""

from __future__ import annotations

import click
from tasknet_edge.cli.main import top


@top
@click.group("recipes", invoke_without_command=True)
@click.pass_context
def recipes_cmd(ctx: click.Context) -> None:
    """List the recipes: the built-in ones (the paper's experiments) and installed plugins (entry points of
    group 'tasknet_edge.recipes').  A recipe file (.toml or .py) works wherever a name does."""
    if ctx.invoked_subcommand is not None:
        return
    from tasknet_edge.recipes import RECIPES
    from tasknet_edge.recipes.user import ENTRY_POINT_GROUP, plugin_entry_points

    plugins = {n: ep for n, ep in plugin_entry_points().items() if n not in RECIPES}
    rows = [(name, "built-in", r.summary) for name, r in RECIPES.items()]
    rows += [(name, f"plugin {getattr(getattr(ep, 'dist', None), 'name', '?')}", ep.value)
             for name, ep in sorted(plugins.items())]
    width = max(len(n) for n, _, _ in rows)
    kind = max(len(k) for _, k, _ in rows)
    for name, k, summary in rows:
        click.echo(f"{name:<{width}}  {k:<{kind}}  {summary}")
    click.echo(f"\nown recipes: a .toml or .py file ('tasknet recipes show FILE'), or a plugin in entry-point "
               f"group {ENTRY_POINT_GROUP!r}", err=True)


@recipes_cmd.command("show")
@click.argument("recipe")
@click.option("--resolve", is_flag=True, help="also build the task network (a recipe file's build function or "
              "program runs) to find cuts = 'auto' and check its output")
def show_cmd(recipe: str, resolve: bool) -> None:
    """Print RECIPE's configuration (JSON): data, task network, cuts, defaults.  Reading a recipe file runs
    nothing it names; --resolve builds its network."""
    import json

    from tasknet_edge.recipes import get_recipe
    from tasknet_edge.recipes.user import ConfigRecipe

    rec = get_recipe(recipe)
    if isinstance(rec, ConfigRecipe):
        if resolve:
            rec.build_task_model()  # checks its output on the declared input shape
        info = rec.describe(resolve)
    else:
        info = rec.describe()
    click.echo(json.dumps(info, indent=2, default=str, allow_nan=False))
