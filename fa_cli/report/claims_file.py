"""Reading a claims file: the claims, the conditions they compare, their tests and endpoints.

What each test means and how a verdict is reached is in :mod:`fa_cli.report.claims`, which
evaluates what this module reads.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fa_cli.errors import FaError
from fa_cli.report.behaviour import ENDPOINTS, known_endpoint

TESTS = ("better", "not_worse", "comparable", "slightly_better", "at_least", "at_most", "trend", "overhead",
         "attention_below_uniform")
_CONDITION_KEYS = {"env", "arch", "frame_stack", "noise"}
DEFAULT_ENDPOINTS = ("eval_last25", ("eval_final", "train_last10", "eval_auc"))


class ClaimsError(FaError, ValueError):
    """A claims file is invalid; the message names the claim and what to fix."""


@dataclass(frozen=True)
class ConditionRef:
    """Which condition a claim means: env, arch, frame stack and noise label (``clean``, ``uniform-20``)."""

    env: str
    arch: str
    frame_stack: int
    noise: str

    @property
    def condition(self) -> str:
        return condition_label(self.env, self.arch, self.frame_stack, self.noise)


def condition_label(env: str, arch: str, frame_stack: Any, noise: str) -> str:
    """A condition's label, ``env|arch|F4|noise`` (a pooled claim's may hold braces, ``F{1,2}``)."""
    return f"{env}|{arch}|F{frame_stack}|{noise}"


Stratum = tuple[ConditionRef, ConditionRef | None]  # (a, b) of one comparison; b None for one-condition tests


@dataclass(frozen=True)
class Claim:
    """One comparison of one claim (a claim with a ``for`` grid is several), over one or more strata.

    :param strata: the (a, b) pairs compared: one, or one per combination of the pooled grid keys
    :param a_label: a's condition label; pooled values shown in braces, e.g. ``...|uniform-{10,20,40,100}``
    :param b_label: b's, or None for a test of one condition
    :param family: the multiplicity family (Holm within it)
    :param endpoint: the endpoint this claim is pinned to, or None for the file's primary and sensitivity ones
    :param xs: for ``trend``, the pooled grid key's value of each stratum
    """

    id: str
    paper: str
    test: str
    strata: tuple[Stratum, ...]
    a_label: str
    b_label: str | None = None
    margin: float = 0.0
    value: float | None = None
    where: str = ""
    family: str = ""
    endpoint: str | None = None
    direction: str = "decreasing"
    xs: tuple[float, ...] = ()

    @property
    def pooled(self) -> bool:
        return len(self.strata) > 1 and self.test != "trend"


@dataclass(frozen=True)
class ClaimsFile:
    """A claims file read: its endpoints (declared before any tally) and its expanded claims."""

    primary: str
    sensitivity: tuple[str, ...]
    claims: tuple[Claim, ...]

    def __iter__(self):
        return iter(self.claims)

    def __len__(self) -> int:
        return len(self.claims)


# --- reading a claims file ----------------------------------------------------------------


def load_claims(path: Path) -> ClaimsFile:
    """Read and expand a claims file (iterates as its claims). :raises ClaimsError: unreadable or invalid"""

    try:
        if Path(path).exists() and not Path(path).is_file():  # a FIFO would block the read forever
            raise ClaimsError(f"claims file {path} is not a regular file (a FIFO, folder or device): pass a TOML file")
        data = tomllib.loads(Path(path).read_text(encoding="utf-8").removeprefix("\ufeff"))
    except OSError as exc:
        raise ClaimsError(f"cannot read claims file {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ClaimsError(f"claims file {path} is not valid TOML: {exc}") from None
    defaults = data.get("defaults", {})
    entries = data.get("claim", [])
    if not isinstance(entries, list) or not entries:
        raise ClaimsError(f"claims file {path} has no [[claim]] tables")
    claims: list[Claim] = []
    for index, entry in enumerate(entries):
        claims.extend(_expand(entry, defaults, f"{path}: claim {entry.get('id', index + 1)!r}"))
    ids = [c.id for c in claims]
    if len(ids) != len(set(ids)):
        raise ClaimsError(f"claims file {path}: ids must be unique after expansion ({sorted(i for i in ids if ids.count(i) > 1)[0]!r} repeats)")
    endpoints = data.get("endpoints", {})
    primary = endpoints.get("primary", DEFAULT_ENDPOINTS[0])
    sensitivity = tuple(endpoints.get("sensitivity", DEFAULT_ENDPOINTS[1]))
    for name in (primary, *sensitivity, *(c.endpoint for c in claims if c.endpoint)):
        if not known_endpoint(name):
            raise ClaimsError(f"claims file {path}: unknown endpoint {name!r}; use one of {', '.join(ENDPOINTS)}")
    return ClaimsFile(primary, tuple(e for e in sensitivity if e != primary), tuple(claims))


def _expand(entry: dict[str, Any], defaults: dict[str, Any], where: str) -> list[Claim]:
    unknown = set(entry) - {"id", "paper", "source", "test", "a", "b", "margin", "value", "for", "pool", "family",
                            "endpoint", "direction", "x"}
    if unknown:
        raise ClaimsError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    for key in ("id", "paper", "test", "a"):
        if key not in entry:
            raise ClaimsError(f"{where}: missing {key!r}")
    test = entry["test"]
    if test not in TESTS:
        raise ClaimsError(f"{where}: unknown test {test!r}; use one of {', '.join(TESTS)}")
    needs_b = test in ("better", "not_worse", "comparable", "slightly_better", "overhead")
    if needs_b != ("b" in entry):
        raise ClaimsError(f"{where}: test {test!r} {'needs' if needs_b else 'takes no'} condition 'b'")
    if test in ("at_least", "at_most") and not isinstance(entry.get("value"), (int, float)):
        raise ClaimsError(f"{where}: test {test!r} needs a numeric 'value'")
    grid = entry.get("for", {})
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ClaimsError(f"{where}: 'for' must map names to non-empty lists, e.g. for = {{ dims = [10, 20] }}")
    pool = entry.get("pool", [])
    if not isinstance(pool, list) or not all(name in grid for name in pool):
        raise ClaimsError(f"{where}: 'pool' must list names of its 'for' grid, e.g. pool = [\"dims\"] with for = {{ dims = [10, 20] }}")
    if test in ("comparable", "slightly_better", "overhead") and not entry.get("margin", 0) > 0:
        raise ClaimsError(f"{where}: test {test!r} needs a positive 'margin'")
    if test == "trend" and (entry.get("x") not in pool or entry.get("direction", "decreasing") not in ("decreasing", "increasing")):
        raise ClaimsError(f"{where}: test 'trend' needs x = a pooled grid name (e.g. x = \"dims\", pool = [\"dims\"]) "
                          "and direction = \"decreasing\" or \"increasing\"")
    # In the order written: ids read like the grid, e.g. fa-beats-ppo-uniform-20.
    expanded = [n for n in grid if n not in pool]
    shown = {n: "{" + ",".join(str(v) for v in grid[n]) + "}" for n in pool}  # a pooled key in a label
    claims = []
    for values in itertools.product(*(grid[n] for n in expanded)):
        fill = dict(zip(expanded, values))
        cells = [fill | dict(zip(pool, pooled)) for pooled in itertools.product(*(grid[n] for n in pool))]
        strata = tuple(
            (_condition(entry["a"], defaults, cell, where), _condition(entry["b"], defaults, cell, where) if needs_b else None)
            for cell in cells
        )
        claims.append(
            Claim(
                id=entry["id"] + "".join(f"-{v}" for v in values),
                paper=str(entry["paper"]),
                test=test,
                strata=strata,
                a_label=_label(entry["a"], defaults, fill | shown, where),
                b_label=_label(entry["b"], defaults, fill | shown, where) if needs_b else None,
                margin=float(entry.get("margin", 0.0)),
                value=float(entry["value"]) if "value" in entry else None,
                where=str(entry.get("source", "")),
                family=str(entry.get("family", entry["id"])),
                endpoint=entry.get("endpoint"),
                direction=str(entry.get("direction", "decreasing")),
                xs=tuple(float(cell[entry["x"]]) for cell in cells) if test == "trend" else (),
            )
        )
    return claims


def _filled(raw: Any, defaults: dict[str, Any], fill: dict[str, Any], where: str) -> dict[str, str]:
    """The condition table ``raw`` over the defaults, each value with its placeholders filled."""
    if not isinstance(raw, dict):
        raise ClaimsError(f"{where}: a condition is a table such as {{ arch = \"mlp\", noise = \"clean\" }}")
    merged = {k: v for k, v in defaults.items() if k in _CONDITION_KEYS} | raw
    unknown = set(merged) - _CONDITION_KEYS
    if unknown:
        raise ClaimsError(f"{where}: unknown condition key(s) {', '.join(sorted(unknown))}")
    missing = _CONDITION_KEYS - set(merged)
    if missing:
        raise ClaimsError(f"{where}: condition lacks {', '.join(sorted(missing))} (set it there or in [defaults])")
    try:
        return {k: str(v).format(**fill) for k, v in merged.items()}
    except (KeyError, ValueError) as exc:
        raise ClaimsError(f"{where}: cannot fill the condition {raw}: {exc}") from None


def _condition(raw: Any, defaults: dict[str, Any], fill: dict[str, Any], where: str) -> ConditionRef:
    text = _filled(raw, defaults, fill, where)
    try:
        stack = int(text["frame_stack"])
    except ValueError:
        raise ClaimsError(f"{where}: frame_stack must be a whole number, not {text['frame_stack']!r}") from None
    return ConditionRef(env=text["env"], arch=text["arch"], frame_stack=stack, noise=text["noise"])


def _label(raw: Any, defaults: dict[str, Any], fill: dict[str, Any], where: str) -> str:
    """A condition's label as :attr:`ConditionRef.condition` writes it; pooled values may stand in braces."""
    text = _filled(raw, defaults, fill, where)
    return condition_label(text["env"], text["arch"], text["frame_stack"], text["noise"])
