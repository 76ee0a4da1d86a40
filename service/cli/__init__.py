"""The `sdp` command line. Each command group lives in its own module and registers itself here."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="sdp",
    help="sdp-service: continual robot learning with Sparse Diffusion Policy.\n\n"
    "Teach tasks from demonstrations without forgetting old ones, transfer to new tasks by training "
    "only a router, and serve any registered task over HTTP.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    # Imported here so that `sdp --help` stays fast and each module stays independent.
    from service.cli import client_cmds, datasets, db, demos, serve, task_cmds, worker  # noqa: F401


def main() -> None:
    _register()
    app()
