"""``tasknet init``: write a runnable recipe file for a user's own network and data."""

from __future__ import annotations

import click
from tasknet_edge.cli.main import top


@top
@click.command("init")
@click.option("--model", "model_spec", required=True, help="FILE.py:FUNCTION that builds the network.")
@click.option("--weights", type=click.Path(dir_okay=False), default=None,
              help="Its trained weights (a state dict, loaded as data); without: 'tasknet pretrain' trains it.")
@click.option("--data", "data", required=True, type=click.Path(),
              help="A folder of class folders of images (optionally under train/ valid/ test/), or an .npz.")
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="The recipe file to write (default: <model file's name>.toml beside the model file).")
@click.option("--name", default=None, help="The recipe's name (default: the model file's name).")
@click.option("--force", is_flag=True, help="Overwrite an existing recipe file.")
def init_cmd(model_spec: str, weights: str | None, data: str, out: str | None, name: str | None,
             force: bool) -> None:
    """Look at the data (format, split folders, classes, input shape) and the network (a dry forward pass:
    output width, cut points) and write a commented recipe TOML that runs as it is.  What cannot be
    inferred is refused in one line, and nothing is written."""
    from tasknet_edge.recipes.init_recipe import init_recipe

    path, d, m = init_recipe(model_spec, data, out, weights=weights, name=name, force=force)
    click.echo(f"wrote {path}: {d.format} {d.path} ({d.num_classes} classes, input {'x'.join(map(str, d.input_shape))}"
               f"{', splits ' + ', '.join(d.splits) if d.splits else ''}), network {m.build} ({m.width} outputs, "
               f"{len(m.cuts)} cut points: {', '.join(c.path for c in m.cuts)})")
    click.echo(f"next: tasknet pretrain {path}")
