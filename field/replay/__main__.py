"""``python -m field.replay record | replay | demo-traces``: the commands on their own."""

from __future__ import annotations

import typer

from field.replay.commands import register

app = typer.Typer(
    help="Parkwise traffic recorder and replayer.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
register(app)

if __name__ == "__main__":
    app()
