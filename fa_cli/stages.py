"""How a long library call tells its progress: a callback the caller may pass, never a print.

A call that can take more than a few seconds (a report, an export, a video, a prune, a backup)
takes ``progress``: ``progress(stage, done, total)`` is called as it goes, with the stage's name
(``"drawing figures"``, ``"rendering"``, ``"notice: ..."`` for a warning worth a look), and where the
stage counts something, how many of ``total`` are done (``total`` None: not known ahead). The CLI
renders it (:class:`fa_cli.cli.display.StageProgress`); a notebook may pass ``print``-like
functions of its own, or nothing.
"""

from __future__ import annotations

from collections.abc import Callable

ProgressCallback = Callable[[str, "int | None", "int | None"], None]


def tell(progress: ProgressCallback | None, stage: str, done: int | None = None, total: int | None = None) -> None:
    """Call ``progress`` if there is one (``None``/``False``: nobody asked)."""
    if progress:
        progress(stage, done, total)
