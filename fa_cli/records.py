"""What the worker writes into ``metrics`` rows, and how readers get it back.

Three kinds of row, all with the job's step in ``timestep``:

- ``eval``: one per eval point. ``value`` is the mean deterministic return;
  ``data`` holds ``returns`` and ``lengths`` (one per episode), ``episodes`` (each
  episode's behaviour and ``outcome``, the env's own verdict: see
  :class:`fa_cli.envs.BehaviourRecorder`), ``outcomes`` (episodes per outcome),
  ``behaviour`` (the numeric behaviour keys' means), ``action_std`` (how much the
  deterministic actions vary over the eval) and, for attention archs, ``attention``
  (see :func:`attention_summary`). Rows written before per-episode behaviour have
  only ``behaviour``, whose LunarLander ``landed`` is the pose probe that
  ``at_rest_in_pad`` now names.
- ``episodes``: the training episodes (Monitor's return and length) of one
  stretch of training, ending at ``timestep``, as columns:
  ``{"t": [step at episode end, ...], "r": [return, ...], "l": [length, ...]}``;
  ``value`` is their mean return. One row per stretch instead of one per episode
  keeps a 1M-step LunarLander run at ~20 rows instead of ~4,300.
- ``ppo``: PPO's diagnostics of every update in the stretch, as columns:
  ``{"t": [step of the update, ...], "keys": {"train/approx_kl": [...], ...}}``;
  ``value`` is the number of updates. Keys are SB3's logger names.

A stretch ends where a checkpoint is written, so a resume, which discards rows
past its checkpoint, never splits a row.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

EVAL, EPISODES, PPO = "eval", "episodes", "ppo"
KINDS = (EVAL, EPISODES, PPO)


def _finite(value: float, digits: int = 6) -> float | None:
    value = float(value)
    return float(f"{value:.{digits}g}") if math.isfinite(value) else None


def episodes_row(episodes: Sequence[tuple[int, float, int]], end: int) -> dict[str, Any] | None:
    """A row for training episodes ``(step, return, length)`` that ended by ``end``; None if none."""
    if not episodes:
        return None
    return {
        "kind": EPISODES,
        "timestep": end,
        "value": float(sum(r for _, r, _ in episodes) / len(episodes)),
        "data": {"t": [int(t) for t, _, _ in episodes], "r": [round(float(r), 3) for _, r, _ in episodes],
                 "l": [int(n) for _, _, n in episodes]},
    }


def expand_episodes(data: dict[str, Any]) -> list[tuple[int, float, int]]:
    """The ``(step, return, length)`` triples of an ``episodes`` row."""
    return list(zip(data["t"], data["r"], data["l"], strict=True))


def ppo_row(updates: Sequence[tuple[int, dict[str, float]]], end: int) -> dict[str, Any] | None:
    """A row for PPO updates ``(step, {key: value})`` up to ``end``; None if none."""
    if not updates:
        return None
    keys = sorted({k for _, values in updates for k in values})
    return {
        "kind": PPO,
        "timestep": end,
        "value": float(len(updates)),
        "data": {"t": [int(t) for t, _ in updates],
                 "keys": {k: [_finite(v[k]) if k in v else None for _, v in updates] for k in keys}},
    }


def expand_ppo(data: dict[str, Any]) -> list[tuple[int, dict[str, float]]]:
    """The ``(step, {key: value})`` pairs of a ``ppo`` row (keys without a value left out)."""
    columns = data["keys"]
    return [
        (t, {k: column[i] for k, column in columns.items() if column[i] is not None})
        for i, t in enumerate(data["t"])
    ]


def attention_summary(
    mass_on_noisy: Sequence[Sequence[float]] | None,
    entropy: Sequence[float],
    *,
    tokens: int,
    noisy: Iterable[int],
    matrix: Sequence[Sequence[float]] | None,
) -> dict[str, Any]:
    """The ``attention`` entry of an eval row.

    :param mass_on_noisy: per head, ``[real-feature queries, noisy queries]``: the mean
        attention mass that a query of that group puts on noisy keys (None without noise)
    :param entropy: per head, the mean entropy (nats) of an attention row
    :param tokens: d, the number of feature tokens
    :param noisy: the noisy tokens' positions
    :param matrix: the head- and sample-averaged d x d attention matrix, or None to not store it
    """
    noisy = list(noisy)
    entry: dict[str, Any] = {
        "entropy": _finite(sum(entropy) / len(entropy)),
        "entropy_by_head": [_finite(e) for e in entropy],
        "max_entropy": _finite(math.log(tokens)),
        "tokens": tokens,
    }
    if mass_on_noisy is not None and noisy:
        heads = len(mass_on_noisy)
        real_fraction = (tokens - len(noisy)) / tokens
        entry.update(
            uniform_share=len(noisy) / tokens,
            real_to_noisy=_finite(sum(m[0] for m in mass_on_noisy) / heads) if real_fraction else None,
            noisy_to_noisy=_finite(sum(m[1] for m in mass_on_noisy) / heads),
            real_to_noisy_by_head=[_finite(m[0]) for m in mass_on_noisy] if real_fraction else None,
            noisy_to_noisy_by_head=[_finite(m[1]) for m in mass_on_noisy],
        )
        # all queries together, as reported before the split (weighted by group size)
        entry["noise_share"] = _finite(
            sum(real_fraction * m[0] + (1 - real_fraction) * m[1] for m in mass_on_noisy) / heads
        )
    if matrix is not None:
        entry["matrix"] = [[round(float(x), 5) for x in row] for row in matrix]
    return entry
