"""Text that came from elsewhere (a database, a spec, a log) made safe to show on a terminal.

A database may have been written by anyone: its names, errors and log lines are
data, never rich markup and never terminal control sequences. :func:`plain` drops
control characters and cuts what is too long; :func:`shown` also escapes rich
markup, for strings that go into a rich ``console.print`` or table cell.
"""

from __future__ import annotations

import re
from typing import Any


# C0 controls but tab and newline, DEL, and C1 controls (CSI, OSC, ... have 8-bit forms too).
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")
# The same, with tab and newline: what a name (one line) may not hold.
_NAME_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")
# A run of non-space characters this long is cut in messages (a 10 MB name gives no 10 MB line).
MAX_SHOWN_RUN = 200


def has_control(text: str) -> bool:
    """Whether ``text`` holds a control character (newline and tab included): names may not."""
    return _NAME_CONTROL.search(text) is not None


def cut(text: str, limit: int = MAX_SHOWN_RUN) -> str:
    """``text`` with at most ``limit`` characters, saying how long it was when cut."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"


def plain(value: Any, *, limit: int | None = MAX_SHOWN_RUN, one_line: bool = False) -> str:
    """``value`` as text with control characters replaced by ``?`` and every long run of
    non-space characters cut.

    :param value: anything; None becomes ``""``
    :param limit: the longest run of non-space characters kept (None: no cut)
    :param one_line: also replace newlines and tabs (a table cell, a one-line message)
    """
    text = "" if value is None else str(value)
    text = (_NAME_CONTROL if one_line else _CONTROL).sub("?", text)
    if limit is not None and len(text) > limit:
        text = re.sub(r"\S{%d,}" % (limit + 1), lambda m: cut(m.group(0), limit), text)
    return text


def shown(value: Any, *, limit: int | None = MAX_SHOWN_RUN, one_line: bool = True) -> str:
    """:func:`plain` with rich markup escaped: safe inside ``console.print`` and table cells."""
    from rich.markup import escape  # rich only where text is printed: the library and the queue need none

    return escape(plain(mask_password(str(value)) if value is not None else "", limit=limit, one_line=one_line))


# ``password=...`` (and its usual spellings) in a URL's query string or a libpq keyword string.
_QUERY_PASSWORD = re.compile(r"(?i)(\b(?:password|passwd|pass|pwd)=)[^&#\s']*")


def mask_password(text: str) -> str:
    """``text`` with every database password replaced by ``***``: the ``user:password@`` of each
    URL in it (well-formed or not) and ``password=`` in query strings.

    :param text: a URL, or a message that may quote one
    """
    def userinfo(match: re.Match[str]) -> str:
        rest = match.group(2)
        if match.group(1).lower().startswith("sqlite"):
            return match.group(0)  # a path: its ":" and "@" are part of a file name
        # The userinfo ends at the last "@" before the path or query starts after it.
        head = re.split(r"[?#\s']", rest, maxsplit=1)[0]
        at = head.rfind("@")
        if at < 0 or ":" not in head[:at]:
            return match.group(0)
        user = head[:at].split(":", 1)[0]
        return f"{match.group(1)}{user}:***{rest[at:]}"

    # The scheme is bounded and starts a word, so a long run of letters costs one pass, not n^2.
    text = re.sub(r"(?<![A-Za-z0-9+.\-])([A-Za-z][A-Za-z0-9+.\-]{0,40}://)(\S*)", userinfo, text)
    return _QUERY_PASSWORD.sub(r"\1***", text)


def safe_name(text: str) -> str:
    """A file-name-safe form of ``text`` (env ids keep their dashes and dots)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text)
