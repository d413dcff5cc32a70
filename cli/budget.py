"""``--budget-mib``: the Edge TPU's on-chip parameter budget, one option type for every command that takes it
(check, export, bench split), so each command accepts and refuses the same values."""

from __future__ import annotations

from typing import Any

import click

from tasknet_edge.check.facts import BUDGET_RULE, MIB, valid_budget_bytes


class BudgetMiB(click.ParamType):
    """A budget in MiB, valid by :data:`~tasknet_edge.check.facts.BUDGET_RULE`."""

    name = "MIB"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        try:
            mib = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number of MiB; valid: {BUDGET_RULE}", param, ctx)
        if not valid_budget_bytes(mib * MIB):
            self.fail(f"{value!r} is out of range; valid: {BUDGET_RULE}", param, ctx)
        return mib


BUDGET_MIB = BudgetMiB()


def budget_option(default: float | None, help: str) -> Any:
    """The ``--budget-mib`` option with the shared type; ``default`` None lets the command's library pick."""
    return click.option("--budget-mib", type=BUDGET_MIB, default=default, show_default=default is not None,
                        help=help)
