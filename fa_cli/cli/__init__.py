"""The ``fa`` command: thin Typer commands over the library (:mod:`fa_cli.cli.app`).

The entry point is ``fa = "fa_cli.cli:main"``; ``python -m fa_cli.cli`` runs the same.
"""

from fa_cli.cli.app import app, main

__all__ = ["app", "main"]
