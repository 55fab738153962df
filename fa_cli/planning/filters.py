"""``KEY=VALUE`` job filters: ``fa plan --only``, ``fa cancel --where``, ``fa prioritize --where``, ...

One parser for every command, two ways to apply the result: against a
:class:`~fa_cli.config.JobConfig` (planning, before anything is stored) and as
a SQL condition on the ``jobs`` table, whose filter fields are real columns
(schema revision 0002), so that selecting jobs never decodes their configs.
Values of one key are alternatives (``--where seed=0 --where seed=1``);
different keys must all match.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import ColumnElement, and_, or_, true

from fa_cli.config import MAX_DB_INT, NOISE_MODES, NOISE_TYPES, JobConfig
from fa_cli.db.models import Job
from fa_cli.errors import FilterError
from fa_cli.untrusted import cut

FILTER_KEYS = ("phase", "env", "arch", "frame_stack", "noise", "noise_type", "noise_mode", "dims", "seed", "variant")
_INTEGER_KEYS = ("frame_stack", "dims", "seed")
_VARIANT = re.compile(r"[a-z0-9.+-]+")  # JobConfig.variant's tags, or "none"


@dataclass(frozen=True)
class Filters:
    """Parsed filters: for each key, the values any one of which may match."""

    values: dict[str, frozenset[str]]

    def __bool__(self) -> bool:
        return bool(self.values)

    def matches(self, config: JobConfig) -> bool:
        """Whether a job config passes every key."""
        fields = job_fields(config)
        return all(fields[key] in allowed for key, allowed in self.values.items())

    def clause(self) -> ColumnElement[bool]:
        """The same test as a SQL condition on ``jobs``."""
        return and_(true(), *(or_(*(_column_test(key, v) for v in sorted(allowed))) for key, allowed in self.values.items()))


def _cut(text: str) -> str:
    return cut(text, 60)


def parse_filters(items: Sequence[str], option: str = "--only") -> Filters:
    """Parse ``KEY=VALUE`` items; ``option`` names the flag in error messages.

    :raises FilterError: on a missing ``=``, an unknown key, or a non-integer where one is needed
    """
    values: dict[str, set[str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not value:
            raise FilterError(f"{option} {item!r}: expected KEY=VALUE, e.g. {option} arch=mlp")
        if key not in FILTER_KEYS:
            raise FilterError(f"{option} {item!r}: unknown key {key!r}; allowed: {', '.join(FILTER_KEYS)}")
        digits = value.removeprefix("-")
        if key in _INTEGER_KEYS and not (digits.isascii() and digits.isdigit()):
            raise FilterError(f"{option} {item!r}: {key} takes an integer, e.g. {option} {key}=4")
        if key in _INTEGER_KEYS and not -MAX_DB_INT <= int(value) <= MAX_DB_INT:
            # The columns are 32-bit on both databases: no job holds such a value.
            raise FilterError(f"{option} {_cut(item)!r}: {key} is at most {MAX_DB_INT:,}, so no job has it (nothing changed)")
        if key == "noise" and _noise_parts(value) is None:
            raise FilterError(
                f"{option} {item!r}: a noise label is 'clean' or TYPE-DIMS[-corrupt], e.g. {option} noise=uniform-20"
            )
        if key == "variant" and not _VARIANT.fullmatch(value):
            raise FilterError(
                f"{option} {item!r}: a variant is 'none' or tags joined by '+', e.g. {option} variant=normalize"
            )
        values.setdefault(key, set()).add(value)
    return Filters({key: frozenset(v) for key, v in values.items()})


def job_fields(config: JobConfig) -> dict[str, str]:
    """The values filters compare against, as strings."""
    return {
        "phase": config.phase,
        "env": config.env_id,
        "arch": config.arch,
        "frame_stack": str(config.frame_stack),
        "noise": config.noise.label,
        "noise_type": config.noise.type,
        "noise_mode": config.noise.mode,
        "dims": str(config.noise.dims),
        "variant": config.variant or "none",
        "seed": str(config.seed),
    }


def _noise_parts(label: str) -> tuple[str, int, str] | None:
    """``uniform-20-corrupt`` -> ("uniform", 20, "corrupt"); the inverse of ``NoiseConfig.label``."""
    if label == "clean":
        return ("none", 0, "append")
    parts = label.split("-")
    mode = "append"
    if len(parts) == 3 and parts[2] in NOISE_MODES and parts[2] != "append":
        mode = parts.pop()
    if len(parts) != 2 or parts[0] not in NOISE_TYPES or parts[0] == "none" or not parts[1].isdigit():
        return None
    return (parts[0], int(parts[1]), mode)


def _column_test(key: str, value: str) -> ColumnElement[bool]:
    if key == "variant":
        # The variant is the condition's fifth part (JobConfig.condition): none, or "...|<tags>".
        if value == "none":
            return ~Job.condition.like("%|%|%|%|%")
        return Job.condition.like(f"%|%|%|%|{value}")  # tags hold no LIKE wildcard (parse_filters)
    if key == "noise":
        noise_type, dims, mode = _noise_parts(value)  # type: ignore[misc]  # validated by parse_filters
        if noise_type == "none":
            return Job.noise_type == "none"  # a clean job's dims and mode carry no meaning
        return and_(Job.noise_type == noise_type, Job.noise_dims == dims, Job.noise_mode == mode)
    column = {
        "phase": Job.phase,
        "env": Job.env_id,
        "arch": Job.arch,
        "frame_stack": Job.frame_stack,
        "noise_type": Job.noise_type,
        "noise_mode": Job.noise_mode,
        "dims": Job.noise_dims,
        "seed": Job.seed,
    }[key]
    return column == (int(value) if key in _INTEGER_KEYS else value)
