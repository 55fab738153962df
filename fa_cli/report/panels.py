"""Which panel of a figure a condition goes in: the preferred frame stack and the noise grid's rows.

Shared by the report's figures and the diagnostics figure, so both lay conditions out alike.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

from fa_cli.config import NOISE_MODES
from fa_cli.report.data import NOISE_ORDER

PREFERRED_STACK = 4  # the paper's stack for every noise run


def preferred_stack(stacks: Iterable[int]) -> int | None:
    counts = Counter(stacks)
    if not counts:
        return None
    if PREFERRED_STACK in counts:
        return PREFERRED_STACK
    return max(counts, key=lambda f: (counts[f], -f))


def noise_row(noise_type: str, mode: str) -> str:
    """The noise grid's row of a condition: the noise type, with ``-corrupt`` for noise added onto real features.

    The two readings never share a panel: appended noisy features (the paper's Fig 4) and noise added to
    the env's own features (e.g. the additive ramp) answer different questions.
    """
    return noise_type if mode == "append" else f"{noise_type}-{mode}"


def ordered_noise_rows(rows: Iterable[str]) -> list[str]:
    """The noise rows among ``rows``, in the noise grid's order: each noise type appended, then added to real features."""
    present = set(rows)
    return [r for r in (noise_row(t, m) for t in NOISE_ORDER[1:] for m in NOISE_MODES) if r in present]


def noise_row_title(row: str) -> str:
    noise_type, _, mode = row.partition("-")
    return f"{noise_type} noise, added to real features" if mode == "corrupt" else f"{noise_type} noise, appended dims"
