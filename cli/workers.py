"""``--jobs`` and ``--threads``: how many worker processes and torch threads a command trains with, one rule
for every command that trains."""

from __future__ import annotations

import click

THREADS = click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
                       help="CPU threads for torch. Small models train fastest on one; on a shared machine "
                            "OpenMP spinning makes extra threads many times slower.")


class Jobs(click.ParamType):
    """``--jobs``: 1 to 64 worker processes, or ``auto`` (this machine's CPU cores, at most the points)."""

    name = "N|auto"

    def convert(self, value, param, ctx) -> int:
        if isinstance(value, int):
            n = value
        elif str(value).strip().lower() == "auto":
            import os

            n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
            return max(1, min(64, n))
        else:
            try:
                n = int(str(value).strip())
            except ValueError:
                self.fail(f"{value!r} is not a number of worker processes; valid: 1 to 64, or auto", param, ctx)
        if not 1 <= n <= 64:
            self.fail(f"{n} worker processes; valid: 1 to 64, or auto", param, ctx)
        return n


JOBS = Jobs()


def set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)
