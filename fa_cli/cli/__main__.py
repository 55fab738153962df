"""``python -m fa_cli.cli``: the ``fa`` command."""

from fa_cli.cli.app import main

main()
