"""Curriculum specs: read a TOML file, validate it, expand its phases into jobs.

A spec is a list of named phases; each phase is a grid over env, arch,
frame_stack, noise (type x dims, one mode) and seeds. Everything else comes from
the env's preset (:mod:`fa_cli.presets`) unless the phase (or ``[defaults]``)
overrides it. See ``jobs/smoke.toml`` for a commented example.
"""

from __future__ import annotations

import copy
import functools
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fa_cli import config as limits
from fa_cli.architectures import ARCHITECTURES
from fa_cli.config import (
    ARCHS,
    ATTENTION_IN,
    DEFAULT_EVAL_EPISODES,
    DEFAULT_EVAL_POINTS,
    DEFAULT_MAX_ATTEMPTS,
    ENGINES,
    SB3_N_STEPS,
    JobConfig,
    NoiseConfig,
)
from fa_cli.db.models import Job
from fa_cli.errors import ConfigError, FilterError, SpecError
from fa_cli.planning.estimate import planned_cpu_hours
from fa_cli.planning.filters import parse_filters
from fa_cli.planning.preflight import check_build, check_ppo, check_sizes
from fa_cli.presets import preset_for
from fa_cli.untrusted import cut, has_control

# Keys a phase (or [defaults]) may hold, with what each means; anything else is an error.
PHASE_KEYS = {
    "name": "phase name (required in a phase)",
    "env": "gymnasium id or list of ids",
    "arch": f"architecture or list of: {', '.join(ARCHS)}",
    "frame_stack": f"int or list of ints, 1 to {limits.MAX_FRAME_STACK}",
    "noise": "'none', or a table {type = [...], dims = [...], mode = 'append'|'corrupt', scale = 1.0}",
    "seeds": "list of seeds (or an int n meaning 0..n-1)",
    "timesteps": "training budget in steps (rounded up to whole rollouts)",
    "n_envs": "parallel training envs",
    "normalize": "VecNormalize on or off",
    "ppo": "table of SB3 PPO keyword overrides",
    "arch_kwargs": "table of attention hyperparameters",
    "attention_in": "'actor' or 'both'",
    "grad_clip": "'global' (SB3's) or 'per_module' (a control)",
    "eval_points": "evaluations per run",
    "eval_episodes": "episodes per evaluation",
    "priority": "higher runs first",
    "max_attempts": "claims before a job is failed",
    "engine": "'sb3' (SB3's PPO.learn) or 'grouped' (a worker trains queued seeds of one condition together)",
}
NOISE_KEYS = {"type", "dims", "mode", "scale"}


@dataclass(frozen=True)
class PlannedJob:
    """A job to insert: its config, where its noise goes, and queue settings that are not part of its identity.

    :param noisy_positions: the indices of one frame that carry noise (:func:`fa_cli.envs.noisy_positions`),
        drawn here at planning so that the queue stores them without knowing about environments
    """

    config: JobConfig
    noisy_positions: tuple[int, ...]
    priority: int = 0
    max_attempts: int = DEFAULT_MAX_ATTEMPTS

    @classmethod
    def of(cls, config: JobConfig, *, priority: int = 0, max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> PlannedJob:
        """Plan ``config``, drawing its noisy positions from its seed."""
        positions = _noisy_positions(config.env_id, config.noise, config.seed)
        return cls(config, positions, priority=priority, max_attempts=max_attempts)

    @property
    def cpu_hours(self) -> float:
        """Estimated single-core hours at the plan-time rate (:func:`fa_cli.planning.estimate.planned_cpu_hours`)."""
        return planned_cpu_hours(self.config)


def load_spec(path: Path) -> dict[str, Any]:
    """Parse a spec file with tomllib. :raises SpecError: missing file or bad TOML."""
    if not path.is_file():
        raise SpecError(f"{path}: no such spec file (see jobs/ for examples)")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SpecError(f"{path}: cannot read the spec: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise SpecError(
            f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} on line {line}); TOML must be UTF-8: "
            "re-save the file as UTF-8"
        ) from None
    text = text.removeprefix("\ufeff")  # a byte-order mark some editors write: not part of the TOML
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: TOML does not parse: {exc}") from None
    except RecursionError:
        raise SpecError(f"{path}: TOML nested too deeply to parse; flatten the arrays or tables") from None


@functools.lru_cache(maxsize=4096)  # a curriculum shares env, noise and seed across archs and stacks
def _noisy_positions(env_id: str, noise: NoiseConfig, seed: int) -> tuple[int, ...]:
    from fa_cli.envs import noisy_positions, validate_env

    return tuple(noisy_positions(validate_env(env_id, noise), noise, seed))


def expand_spec(
    path: Path,
    *,
    only: list[str] | None = None,
    timesteps: int | None = None,
    seeds: int | None = None,
    build: bool = True,
) -> list[PlannedJob]:
    """Read, validate and expand a spec into planned jobs, in spec order.

    :param only: ``KEY=VALUE`` filters (keys: see :data:`fa_cli.planning.filters.FILTER_KEYS`); a job must match all
    :param timesteps: override every phase's budget
    :param seeds: override every phase's seeds with ``0..seeds-1``
    :param build: also build each distinct policy once, with torch and SB3
        (:func:`fa_cli.planning.preflight.check_build`, about 2 s); without it every other check
        still runs, torch-free (``fa plan --dry-run``)
    :raises SpecError: one line naming the file, phase and key
    """
    data = load_spec(path)
    unknown_top = set(data) - {"defaults", "phase"}
    if unknown_top:
        raise SpecError(f"{path}: unknown top-level key {sorted(unknown_top)[0]!r}; allowed: defaults, phase")
    defaults = data.get("defaults", {})
    phases = data.get("phase", [])
    if not isinstance(defaults, dict) or not isinstance(phases, list) or not phases:
        raise SpecError(f"{path}: a spec needs at least one [[phase]] table (and [defaults] must be a table)")
    try:
        filters = parse_filters(only or [], option="--only")
    except FilterError as exc:
        raise SpecError(str(exc)) from None
    planned: list[PlannedJob] = []
    names: set[str] = set()
    for index, phase in enumerate(phases):
        where = f"{path}: phase {phase.get('name', index + 1)!r}" if isinstance(phase, dict) else f"{path}: phase {index + 1}"
        if not isinstance(phase, dict):
            raise SpecError(f"{where}: must be a table")
        merged = _merge(defaults, phase)
        if timesteps is not None:
            merged["timesteps"] = timesteps
        if seeds is not None:
            merged["seeds"] = seeds
        try:
            jobs = _expand_phase(merged, build=build)
        except (ConfigError, SpecError) as exc:
            raise SpecError(f"{where}: {exc}") from None
        if merged["name"] in names:
            raise SpecError(f"{where}: phase name used twice; give each phase its own name")
        names.add(merged["name"])
        planned.extend(job for job in jobs if filters.matches(job.config))
    return planned


def _merge(defaults: dict[str, Any], phase: dict[str, Any]) -> dict[str, Any]:
    merged = copy.deepcopy(defaults)
    for key, value in phase.items():
        if key in ("ppo", "arch_kwargs") and isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _as_list(value: Any, key: str, kind: type | tuple[type, ...]) -> list[Any]:
    values = value if isinstance(value, list) else [value]
    if not values:
        raise SpecError(f"key {key!r} is an empty list; give at least one value")
    for item in values:
        if not isinstance(item, kind) or (kind is int and isinstance(item, bool)):
            raise SpecError(f"key {key!r} has {item!r}; expected {PHASE_KEYS[key]}")
    return values


def _positive_int(merged: dict[str, Any], key: str, default: int, limit: str) -> int:
    """An integer >= 1 and at most ``limits.<limit>``."""
    value = merged.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise SpecError(f"key {key!r} must be an integer >= 1 (got {value!r})")
    _within(key, value, limit)
    return value


def _within(key: str, value: int, limit: str, what: str = "") -> None:
    """Refuse ``value`` above the limit ``limits.<limit>``, naming it."""
    bound = getattr(limits, limit)
    if value > bound:
        raise SpecError(
            f"key {key!r} asks for {value:,}{what}; fa's limit is {bound:,} ({limit} in fa_cli/config.py, "
            "far above what a real run needs)"
        )


def _check_values(key: str, value: Any, json_ints: bool = False) -> None:
    """Everything stored fits both databases: no NUL in a string, finite floats, and in the
    ppo and arch_kwargs tables (stored as JSON, ``json_ints``) integers exact in JSON."""
    if isinstance(value, str):
        if "\x00" in value:
            raise SpecError(f"key {key!r} contains a NUL character (\\u0000); remove it")
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise SpecError(f"key {key!r} is {value}; give a finite number")
    elif isinstance(value, int) and not isinstance(value, bool) and json_ints:
        if abs(value) > limits.MAX_JSON_INT:
            raise SpecError(f"key {key!r} is {value:,}, beyond what fa stores exactly (|x| <= 2^53)")
    elif isinstance(value, dict):
        for name, item in value.items():
            _check_values(f"{key}.{name}", item, json_ints)
            if "\x00" in name:
                raise SpecError(f"key {key!r} has a key with a NUL character (\\u0000); remove it")
    elif isinstance(value, list):
        for item in value:
            _check_values(key, item, json_ints)


def _noise_grid(value: Any) -> list[NoiseConfig]:
    if value in (None, "none"):
        return [NoiseConfig()]
    if not isinstance(value, dict):
        raise SpecError(f"key 'noise' has {value!r}; expected {PHASE_KEYS['noise']}")
    unknown = set(value) - NOISE_KEYS
    if unknown:
        raise SpecError(f"unknown key 'noise.{sorted(unknown)[0]}'; allowed: {', '.join(sorted(NOISE_KEYS))}")
    types = value.get("type", "none")
    types = types if isinstance(types, list) else [types]
    dims = value.get("dims", [])
    dims = dims if isinstance(dims, list) else [dims]
    mode = value.get("mode", "append")
    scale = value.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, int | float):
        raise SpecError(f"key 'noise.scale' has {scale!r}; expected a number above 0 (1 is the paper's noise)")
    if not types:
        raise SpecError("key 'noise.type' is an empty list; give at least one noise type")
    grid = []
    for noise_type in types:
        if noise_type == "none":
            grid.append(NoiseConfig())
            continue
        if not dims:
            raise SpecError(f"noise type {noise_type!r} needs 'noise.dims' (a list of ints >= 1)")
        for k in dims:
            if not isinstance(k, int) or isinstance(k, bool):
                raise SpecError(f"key 'noise.dims' has {k!r}; expected integers >= 1")
            _within("noise.dims", k, "MAX_NOISE_DIMS", " noisy dims")
            grid.append(NoiseConfig(type=noise_type, dims=k, mode=mode, scale=float(scale)))
    return grid


def _seeds(value: Any) -> list[int]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise SpecError(f"key 'seeds' must be >= 1 when given as a count (got {value})")
        _within("seeds", value, "MAX_SEEDS", " seeds")
        return list(range(value))
    seeds = _as_list(value, "seeds", int)
    if any(s < 0 for s in seeds):
        raise SpecError(f"key 'seeds' has a negative seed ({min(seeds)}); seeds are integers >= 0")
    _within("seeds", len(seeds), "MAX_SEEDS", " seeds")
    _within("seeds", max(seeds), "MAX_SEED", " as a seed")
    return seeds


def _arch_kwargs_for(arch: str, given: dict[str, Any], phase_archs: list[str]) -> dict[str, Any]:
    allowed_somewhere = set().union(*(ARCHITECTURES[a].defaults for a in phase_archs))
    unknown = set(given) - allowed_somewhere
    if unknown:
        allowed = ", ".join(sorted(allowed_somewhere)) or "none for these archs"
        raise SpecError(f"unknown key 'arch_kwargs.{sorted(unknown)[0]}'; allowed: {allowed}")
    own = ARCHITECTURES[arch].defaults
    return {**own, **{k: v for k, v in given.items() if k in own}}


def _rollout_size(ppo: dict[str, Any], n_envs: int) -> int:
    return ppo.get("n_steps", SB3_N_STEPS) * n_envs  # an int >= 1: preflight.check_ppo ran


@functools.cache
def _column_limits() -> tuple[dict[str, int], set[str]]:
    """Lengths of the job table's string columns and the names of its integer ones (fa_cli.db.engine)."""
    from sqlalchemy import Integer, String

    lengths = {c.name: c.type.length for c in Job.__table__.columns if isinstance(c.type, String) and c.type.length}
    integers = {c.name for c in Job.__table__.columns if isinstance(c.type, Integer)}
    return lengths, integers


def _check_columns(job: PlannedJob) -> None:
    """The values a job row copies out of its config fit their columns on PostgreSQL too."""
    config = job.config
    lengths, integers = _column_limits()
    values = {
        "phase": config.phase, "env_id": config.env_id, "arch": config.arch, "condition": config.condition,
        "seed": config.seed, "priority": job.priority, "timesteps": config.timesteps,
        "max_attempts": job.max_attempts, "frame_stack": config.frame_stack, "noise_type": config.noise.type,
        "noise_dims": config.noise.dims, "noise_mode": config.noise.mode,
    }
    for column, value in values.items():
        if isinstance(value, str) and column in lengths and len(value) > lengths[column]:
            key = {"phase": "name", "env_id": "env"}.get(column, column)
            raise SpecError(
                f"key {key!r} is {len(value)} characters long; the database column holds at most "
                f"{lengths[column]} (fa_cli/store.py): shorten it"
            )
        if isinstance(value, int) and column in integers and not -limits.MAX_DB_INT <= value <= limits.MAX_DB_INT:
            raise SpecError(
                f"key {column!r} is {value:,}; the database stores it as a 32-bit integer: "
                f"at most {limits.MAX_DB_INT:,} in magnitude (MAX_DB_INT in fa_cli/config.py)"
            )


def _grid(merged: dict[str, Any]) -> tuple[list[str], list[str], list[int], list[NoiseConfig], list[int]]:
    """A phase's keys checked, and its grid: envs, archs, frame stacks, noises and seeds."""
    unknown = set(merged) - set(PHASE_KEYS)
    if unknown:
        raise SpecError(f"unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(PHASE_KEYS)}")
    if not isinstance(merged.get("name"), str) or not merged["name"]:
        raise SpecError("every phase needs a 'name' (a non-empty string)")
    for key, value in merged.items():
        _check_values(key, value, json_ints=key in ("ppo", "arch_kwargs"))
    if has_control(merged["name"]):
        raise SpecError("the phase name holds a control character (a newline, tab or escape): "
                        "give it printable characters only")
    for key in ("env", "arch"):
        if key not in merged:
            raise SpecError(f"missing key {key!r} ({PHASE_KEYS[key]})")
    envs = _as_list(merged["env"], "env", str)
    archs = _as_list(merged["arch"], "arch", str)
    for arch in archs:
        if arch not in ARCHS:
            raise SpecError(f"key 'arch' has unknown arch {arch!r}; allowed: {', '.join(ARCHS)}")
    stacks = _as_list(merged.get("frame_stack", 1), "frame_stack", int)
    for stack in stacks:
        if stack < 1:
            raise SpecError(f"key 'frame_stack' has {stack}; a frame stack is an integer >= 1")
        _within("frame_stack", stack, "MAX_FRAME_STACK", " frames")
    noises = _noise_grid(merged.get("noise"))
    seeds = _seeds(merged.get("seeds", [0]))
    count = len(envs) * len(archs) * len(stacks) * len(noises) * len(seeds)
    _within("seeds", count, "MAX_PLANNED_JOBS", f" jobs ({len(envs)} envs x {len(archs)} archs x {len(stacks)} "
            f"frame stacks x {len(noises)} noises x {len(seeds)} seeds)")
    return envs, archs, stacks, noises, seeds


def _attention_in(merged: dict[str, Any]) -> str:
    value = merged.get("attention_in", "actor")
    if value not in ATTENTION_IN:
        raise SpecError(f"key 'attention_in' has {value!r}; allowed: {', '.join(ATTENTION_IN)}")
    return value


def _expand_phase(merged: dict[str, Any], *, build: bool = True) -> list[PlannedJob]:
    from fa_cli.envs import validate_env

    envs, archs, stacks, noises, seeds = _grid(merged)
    for key in ("ppo", "arch_kwargs"):
        if not isinstance(merged.get(key, {}), dict):
            raise SpecError(f"key {key!r} must be a table ({PHASE_KEYS[key]})")
    priority = merged.get("priority", 0)
    if not isinstance(priority, int) or isinstance(priority, bool):
        raise SpecError(f"key 'priority' must be an integer (got {priority!r})")
    max_attempts = _positive_int(merged, "max_attempts", DEFAULT_MAX_ATTEMPTS, "MAX_ATTEMPTS")
    eval_points = _positive_int(merged, "eval_points", DEFAULT_EVAL_POINTS, "MAX_EVAL_POINTS")
    eval_episodes = _positive_int(merged, "eval_episodes", DEFAULT_EVAL_EPISODES, "MAX_EVAL_EPISODES")
    attention_in = _attention_in(merged)
    engine = merged.get("engine", "sb3")
    if engine not in ENGINES:
        raise SpecError(f"key 'engine' must be one of {', '.join(ENGINES)} (got {engine!r})")
    jobs = []
    for env_id in envs:
        widths = {noise: validate_env(env_id, noise) + noise.appended for noise in noises}
        preset = preset_for(env_id)
        n_envs = _positive_int(merged, "n_envs", preset["n_envs"], "MAX_N_ENVS")
        normalize = merged.get("normalize", preset["normalize"])
        if not isinstance(normalize, bool):
            raise SpecError(f"key 'normalize' must be true or false (got {normalize!r})")
        ppo = _deep_merge(preset["ppo"], merged.get("ppo", {}))
        check_ppo(ppo, n_envs)
        budget = _positive_int(merged, "timesteps", preset["timesteps"], "MAX_TIMESTEPS")
        rollout = _rollout_size(ppo, n_envs)
        budget = -(-budget // rollout) * rollout  # whole rollouts, as SB3's learn() would run
        for stack, noise in itertools.product(stacks, noises):
            _within("frame_stack", stack * widths[noise], "MAX_OBS_WIDTH",
                    f" observation values ({stack} frames x {widths[noise]} features of {env_id} with {noise.label} noise)")
        for arch, stack, noise, seed in itertools.product(archs, stacks, noises, seeds):
            config = JobConfig(
                env_id=env_id,
                arch=arch,
                frame_stack=stack,
                noise=noise,
                seed=seed,
                timesteps=budget,
                n_envs=n_envs,
                normalize=normalize,
                ppo=ppo,
                arch_kwargs=_arch_kwargs_for(arch, merged.get("arch_kwargs", {}), archs),
                # An MLP has no attention to place: one key and one condition whatever the phase says.
                attention_in=attention_in if arch != "mlp" else "actor",
                grad_clip=merged.get("grad_clip", "global"),
                eval_points=eval_points,
                eval_episodes=eval_episodes,
                phase=merged["name"],
                engine=engine,
            )
            job = PlannedJob.of(config, priority=priority, max_attempts=max_attempts)
            _check_columns(job)
            check_sizes(config, stack * widths[noise])  # torch-free: what a dry run checks
            if build:
                check_build(config, stack * widths[noise])
            jobs.append(job)
    return jobs


def checked_row(row: Any) -> tuple[JobConfig, int | None, tuple[int, ...]]:
    """A stored job row's config, checkpoint step and noise positions, checked as ``fa plan`` checks a spec
    (the queue checks each row it claims: a hand edit or a newer fa's row fails its own job).

    :raises ValueError: one line naming the field that is wrong (a hand edit, a newer fa's row)
    """
    def loaded(value: Any, field_name: str) -> Any:
        if not isinstance(value, str):
            return value
        try:
            return json.loads(value)
        except ValueError:
            raise ValueError(f"its {field_name} is not JSON ({cut(value, 60)!r})") from None

    data = loaded(row.config, "config")
    if not isinstance(data, dict):
        raise ValueError(f"its config is not a JSON object (got {type(data).__name__})")
    known = {name for name in JobConfig.__dataclass_fields__}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"config key {cut(unknown[0], 60)!r} is not one this fa knows (a newer fa's field, or a hand "
                         "edit): run it with the fa that planned it, or plan it again")
    noise = data.get("noise", {})
    if not isinstance(noise, dict) or set(noise) - set(NoiseConfig.__dataclass_fields__):
        raise ValueError("config key 'noise' is not a noise table this fa knows")
    try:
        config = JobConfig.from_dict(data)
        if not isinstance(config.ppo, dict) or not isinstance(config.env_id, str):
            raise ConfigError("'ppo' must be a table and 'env_id' a string")
        check_ppo(config.ppo, config.n_envs)
    except (ConfigError, TypeError, ValueError) as exc:
        raise ValueError(f"config: {' '.join(str(exc).split())}") from None
    step = row.checkpoint_step
    if isinstance(step, str):
        step = int(step) if step.isascii() and step.isdigit() else step
    if step is not None and (not isinstance(step, int) or isinstance(step, bool) or step < 0):
        raise ValueError(f"its checkpoint_step {cut(str(step), 60)!r} is not a step")
    positions = loaded(row.noisy_positions, "noisy_positions") or []
    if not isinstance(positions, list) or not all(isinstance(p, int) and not isinstance(p, bool) for p in positions):
        raise ValueError("its noisy_positions is not a list of integers")
    return config, step, tuple(positions)
