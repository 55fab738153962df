"""What every ``fa`` command shares: the consoles, the ``--db`` option, and one line for every error.

Library errors (:class:`~fa_cli.errors.FaError`) become one line on stderr with exit status 2
(``--debug`` shows the traceback instead); so do Typer's own usage errors; an exception fa did not
foresee is one line with exit status 1.
"""

from __future__ import annotations

from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console

from fa_cli.config import MAX_DB_INT
from fa_cli.errors import FaError
from fa_cli.untrusted import shown
from fa_cli.workers.faults import infrastructure_fault


class OneLineUsageErrors(typer.core.TyperGroup):
    """Typer's own usage errors (a bad value, an unknown option or command) as one line, like fa's."""

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return super().make_context(*args, **kwargs)
        except typer._click.exceptions.NoArgsIsHelpError:
            raise
        except typer._click.exceptions.UsageError as exc:
            usage_error(exc)

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except typer._click.exceptions.NoArgsIsHelpError:
            raise
        except typer._click.exceptions.UsageError as exc:
            usage_error(exc)


console = Console()
err_console = Console(stderr=True)
STATE = {"debug": False}

DbOption = Annotated[
    str | None, typer.Option("--db", help="Database URL or SQLite path (default: $FA_DB, else runs.sqlite).")
]


def fail(message: str, code: int = 2) -> NoReturn:
    # Messages quote names and values from specs and databases: no markup, no control characters, no 10 MB line.
    err_console.print(f"[bold red]error:[/] {shown(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def usage_error(exc: Any) -> NoReturn:
    """One line for a click UsageError, with where to find the command's options; exit 2."""
    command = exc.ctx.command_path if exc.ctx is not None else "fa"
    message = " ".join(exc.format_message().split()).rstrip(".")
    fail(f"{message}; see `{command} --help`", 2)


def ids_in_range(value: Any) -> Any:
    """Job ids beyond the id column (32-bit on PostgreSQL, the same limit on SQLite) name no job."""
    for job in value if isinstance(value, list) else [value]:
        if job is not None and not 1 <= job <= MAX_DB_INT:
            fail(f"no job with id {job}; `fa status` lists the jobs (nothing changed)")
    return value


def step_in_range(value: int | None) -> int | None:
    if value is not None and not 0 <= value <= MAX_DB_INT:
        fail(f"no checkpoint at step {value}; `fa status` shows each job's steps (nothing changed)")
    return value


def guarded(func: Any) -> Any:
    """Turn the library's errors into one clear line (or a traceback with --debug)."""
    import functools

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except FaError as exc:
            if STATE["debug"]:
                raise
            fail(str(exc), getattr(exc, "exit_code", 2))  # 1 where the database, not the input, is at fault
        except (typer.Exit, typer.Abort, typer._click.exceptions.ClickException):
            raise
        except Exception as exc:  # a failure fa did not foresee: still one line, exit 1
            if STATE["debug"]:
                raise
            fault = infrastructure_fault(exc)
            if fault is not None:  # the disk or the database server, not the input; the transaction rolled back
                fail(f"database error: {fault}; nothing was changed: fix the database (space, mount, server), then run it again", 1)
            msg = " ".join(str(exc).split()) or "no message"
            fail(f"{type(exc).__name__}: {msg} (unexpected; `fa --debug ...` shows the traceback)", 1)

    return wrapper
