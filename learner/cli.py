"""`dslp-learner`: trains the DSLP model continually from a replay store and publishes weights."""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, help=__doc__.split(":")[1].strip())


def main() -> None:
    """Console-script entry point."""
    app()
