"""One run's complete configuration, and its stable identity.

A :class:`JobConfig` is everything a worker needs to train one agent: the env,
the observation noise, the frame stack, the architecture and every PPO
hyperparameter, already resolved from the env's preset and the spec's
overrides. Its :meth:`JobConfig.key` is a hash of the canonical JSON form, so
the same run planned twice (from one spec or two) is one job.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from fa_cli.errors import ConfigError
from fa_cli.architectures import ARCHS  # the architectures' one registry (torch-free)
from fa_cli.presets import preset_for

NOISE_TYPES = ("none", "ramp", "uniform", "gaussian")
NOISE_MODES = ("append", "corrupt")
ATTENTION_IN = ("actor", "both")
# How PPO's gradient is clipped at max_grad_norm: SB3's one clip of the whole policy, or (a
# labelled control, not SB3's PPO) each of the extractor, actor and critic on its own.
GRAD_CLIPS = ("global", "per_module")
# How a worker trains a job: SB3's PPO.learn, or with the other queued seeds of its condition in one
# process (fa_cli.training.grouped). Not part of a job's identity: either trains the same run.
ENGINES = ("sb3", "grouped")
# Most jobs one grouped worker trains at once: the largest measured group.
MAX_GROUP_SIZE = 5
# Most envs an eval env steps side by side (one per eval episode up to this).
MAX_EVAL_ENVS = 5

# --- Defaults ----------------------------------------------------------------------------
# Each written once here; the commands, the spec reader, the worker and the store read them.

# A lease's length: a worker that dies leaves its job claimable again after this.
DEFAULT_LEASE_SECONDS = 120.0
# How often a running job renews its lease (and reports its progress); shorter than the lease.
DEFAULT_HEARTBEAT_SECONDS = 10.0
# Attempts a job gets before it is failed (a clean stop by a signal does not count).
DEFAULT_MAX_ATTEMPTS = 3
# Deterministic evaluations over a run, and episodes per evaluation (reading 8).
DEFAULT_EVAL_POINTS = 10
DEFAULT_EVAL_EPISODES = 5
# PPO's rollout steps per env when a spec's ppo table sets no n_steps: SB3's own default for PPO.
SB3_N_STEPS = 2048
# How long a worker keeps retrying a full, read-only or unreachable database before it stops
# (``fa work --fault-patience``; fa_cli.workers.faults).
DEFAULT_FAULT_PATIENCE_SECONDS = 600.0
# Seconds before a Slurm time limit that Slurm sends SIGUSR2 (``fa launch slurm --signal-seconds``):
# one Ant rollout and a checkpoint take well under a minute.
DEFAULT_SIGNAL_SECONDS = 180
# A resume at step s reseeds the training envs with their seed + RESUME_RESEED_STRIDE * s: fresh
# episodes that no earlier attempt of the job played (the simulator state is not checkpointed).
# A prime, so resumes at different steps never land on another env's seed of the stack.
RESUME_RESEED_STRIDE = 7919

# --- Limits ------------------------------------------------------------------------------
# Every size a spec (or a command) can ask for is bounded here, once, far above anything a
# real run needs (the paper's largest value is in brackets), so that a typo such as a few
# extra zeros gets one line at plan time instead of a hang, a MemoryError, an overflow in
# the database, or a job that fails every attempt. fa_cli.planning.spec checks them; the messages
# name the limit.

# PostgreSQL's INTEGER, the type of fa's id, seed, budget, priority and attempt columns
# (SQLite's is 64-bit): every value stored in one must fit, the same on both databases.
MAX_DB_INT = 2**31 - 1
# A seed seeds numpy and SB3 (which need < 2**32) and is stored in an INTEGER column.  [2]
MAX_SEED = MAX_DB_INT
# Seeds in one phase.  [3]
MAX_SEEDS = 10_000
# Jobs one phase of a spec may expand to (before --only).  [144]
MAX_PLANNED_JOBS = 100_000
# One job's training budget in steps; rounded up to whole rollouts it still fits MAX_DB_INT.  [4,000,000]
MAX_TIMESTEPS = 1_000_000_000
# Parallel training envs of one job: env i of a stack is seeded seed*1000 + i and eval envs
# from seed*1000 + 500, so training and evaluation worlds stay apart up to 500 (fa_cli.envs).  [16]
MAX_N_ENVS = 500
# Frames stacked into one observation.  [6]
MAX_FRAME_STACK = 64
# Noisy features added to (or corrupting) one frame.  [100]
MAX_NOISE_DIMS = 4_096
# Values in one stacked observation, frame_stack x (env features + appended noise).  [4 x 128]
MAX_OBS_WIDTH = 16_384
# Steps in one PPO rollout, ppo.n_steps x n_envs (and so the largest useful batch_size).  [16,384]
MAX_ROLLOUT_STEPS = 1_048_576
# Observation values the rollout buffer holds, rollout steps x observation width (4 GiB as float32).  [16,384 x 432 = 7.1M]
MAX_ROLLOUT_VALUES = 2**30
# Weights of one job's policy (actor and critic, extractors included), estimated at plan time.  [0.83M]
MAX_PARAMETERS = 100_000_000
# Attention scores of one minibatch, max(batch_size, n_envs) x heads x tokens^2, where the
# tokens are a frame's features (env + noise); 4 GiB as float32.  [128 x 4 x 128^2 = 8.4M]
MAX_ATTENTION_VALUES = 2**30
# PPO epochs over each rollout.  [20]
MAX_EPOCHS = 10_000
# Evaluations per run, and deterministic episodes per evaluation.  [20, 5]
MAX_EVAL_POINTS = 10_000
MAX_EVAL_EPISODES = 10_000
# Claims before a job is failed.  [3]
MAX_ATTEMPTS = 1_000
# Worker processes of one `fa work` (one core each).  [2]
MAX_WORKERS = 1_024
# Integers inside the ppo and arch_kwargs tables, which are stored as JSON: exact in a double.
MAX_JSON_INT = 2**53


def appended_dims(dims: int | None, mode: str | None) -> int:
    """Features noise of ``dims`` in ``mode`` adds to each frame (``corrupt`` noise adds none)."""
    return int(dims or 0) if mode == "append" else 0


@dataclass(frozen=True)
class NoiseConfig:
    """Observation noise of one run (README, readings 1 and 2).

    :param type: ``none``, ``ramp``, ``uniform`` or ``gaussian``
    :param dims: number of noisy dimensions k (0 when ``type`` is ``none``)
    :param mode: ``append`` inserts k noisy features; ``corrupt`` adds noise onto k real ones
    :param scale: multiplies every noise value (the uniform bound, the Gaussian's standard
        deviation, the ramp's slope): 1 is the paper's noise; other values are the input-scale
        control and show in the run's :attr:`JobConfig.variant`
    """

    type: str = "none"
    dims: int = 0
    mode: str = "append"
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.type not in NOISE_TYPES:
            raise ConfigError(f"unknown noise type {self.type!r}; allowed: {', '.join(NOISE_TYPES)}")
        if self.mode not in NOISE_MODES:
            raise ConfigError(f"unknown noise mode {self.mode!r}; allowed: {', '.join(NOISE_MODES)}")
        if self.type == "none":
            if self.dims != 0:
                raise ConfigError(f"noise dims must be 0 when noise type is 'none' (got {self.dims})")
        elif self.dims < 1:
            raise ConfigError(f"noise dims must be >= 1 for noise type {self.type!r} (got {self.dims})")
        if isinstance(self.scale, bool) or not isinstance(self.scale, int | float) or not 0 < self.scale < 1e6:
            raise ConfigError(f"noise scale must be a number above 0 and below 1e6 (got {self.scale!r})")

    @property
    def appended(self) -> int:
        """Features this noise adds to each frame: k in ``append`` mode, none in ``corrupt`` mode."""
        return appended_dims(self.dims, self.mode)

    @property
    def label(self) -> str:
        """Short human label, e.g. ``clean`` or ``uniform-20``."""
        if self.type == "none":
            return "clean"
        suffix = "" if self.mode == "append" else "-corrupt"
        return f"{self.type}-{self.dims}{suffix}"


# JobConfig fields added after runs were stored, with the default their stored configs mean.
_LATER_FIELDS = {"grad_clip": "global"}


@dataclass(frozen=True)
class JobConfig:
    """A fully resolved run. ``phase`` is a label only and is not part of the key.

    :param env_id: gymnasium id, e.g. ``LunarLanderContinuous-v3``
    :param arch: one of :data:`fa_cli.architectures.ARCHS`
    :param frame_stack: number of stacked frames F (>= 1)
    :param noise: the observation noise
    :param seed: seeds the agent, the envs and the noise
    :param timesteps: the training budget in environment steps
    :param n_envs: parallel training envs (preset)
    :param normalize: wrap the envs in VecNormalize (preset)
    :param ppo: keyword arguments for SB3's ``PPO`` (preset plus overrides), JSON-able;
        ``policy_kwargs.activation_fn`` is a name such as ``"relu"``
    :param arch_kwargs: hyperparameters of the attention extractor (d_model, heads, ...)
    :param attention_in: ``actor`` (critic reads the flat observation) or ``both``
    :param grad_clip: :data:`GRAD_CLIPS`: ``global`` is SB3's; ``per_module`` is a control
    :param eval_points: number of evaluations over the run (README, reading 8)
    :param eval_episodes: deterministic episodes per evaluation
    :param engine: ``sb3`` or ``grouped`` (:data:`ENGINES`); like ``phase``, not part of the key
    """

    env_id: str
    arch: str = "mlp"
    frame_stack: int = 1
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    seed: int = 0
    timesteps: int = 100_000
    n_envs: int = 1
    normalize: bool = False
    ppo: dict[str, Any] = field(default_factory=dict)
    arch_kwargs: dict[str, Any] = field(default_factory=dict)
    attention_in: str = "actor"
    grad_clip: str = "global"
    eval_points: int = DEFAULT_EVAL_POINTS
    eval_episodes: int = DEFAULT_EVAL_EPISODES
    phase: str = field(default="default", compare=False)
    engine: str = field(default="sb3", compare=False)

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ConfigError(f"unknown arch {self.arch!r}; allowed: {', '.join(ARCHS)}")
        if self.engine not in ENGINES:
            raise ConfigError(f"unknown engine {self.engine!r}; allowed: {', '.join(ENGINES)}")
        if self.attention_in not in ATTENTION_IN:
            raise ConfigError(f"unknown attention_in {self.attention_in!r}; allowed: {', '.join(ATTENTION_IN)}")
        if self.grad_clip not in GRAD_CLIPS:
            raise ConfigError(f"unknown grad_clip {self.grad_clip!r}; allowed: {', '.join(GRAD_CLIPS)}")
        if self.grad_clip == "per_module" and self.engine == "grouped":
            raise ConfigError("grad_clip = 'per_module' runs on engine 'sb3' only (the grouped engine clips "
                              "each seed's whole policy, as SB3 does); drop engine = 'grouped' from that phase")
        for name in ("frame_stack", "timesteps", "n_envs", "eval_points", "eval_episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1 (got {value!r})")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be an integer >= 0 (got {self.seed!r})")

    def _shallow_dict(self) -> dict[str, Any]:
        # What dataclasses.asdict gives, without its copies (it walks and copies every
        # nested value, ~0.1 ms a config: the bulk of planning 10,000 jobs).
        data = {f.name: getattr(self, f.name) for f in fields(self)}
        data["noise"] = asdict(self.noise)
        return data

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (a copy: changing it leaves the config alone); :meth:`from_dict` inverts it."""
        return copy.deepcopy(self._shallow_dict())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobConfig:
        data = dict(data)
        data["noise"] = NoiseConfig(**data.get("noise", {}))
        return cls(**data)

    def canonical_json(self) -> str:
        """The identity of the run: every field but ``phase`` and ``engine``, keys sorted.

        Fields added after runs were stored (:data:`_LATER_FIELDS`) enter it only when they
        depart from their default, so every stored job keeps its key.
        """
        data = self._shallow_dict()
        del data["phase"], data["engine"]
        for name, default in _LATER_FIELDS.items():
            if data[name] == default:
                del data[name]
        if data["noise"]["scale"] == 1.0:
            data["noise"] = {k: v for k, v in data["noise"].items() if k != "scale"}
        return json.dumps(data, sort_keys=True, separators=(",", ":"))

    @property
    def key(self) -> str:
        """Stable unique key: the first 16 hex digits of the canonical JSON's SHA-256."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

    @property
    def variant(self) -> str:
        """How the run departs from the paper's setup, as ``+``-joined tags (``""`` for none):
        ``normalize`` / ``no-normalize`` (VecNormalize other than the env's preset),
        ``attention-both`` (an attention arch's extractor in the critic too), ``clip-per-module``,
        ``noise-x<scale>``. Runs of different variants are different conditions."""
        tags = []
        if self.normalize != preset_for(self.env_id)["normalize"]:
            tags.append("normalize" if self.normalize else "no-normalize")
        if self.attention_in == "both" and self.arch != "mlp":
            tags.append("attention-both")
        if self.grad_clip == "per_module":
            tags.append("clip-per-module")
        if self.noise.scale != 1.0:
            tags.append(f"noise-x{self.noise.scale:g}")
        return "+".join(tags)

    @property
    def condition(self) -> str:
        """What a report groups seeds by: env, arch, stack, noise, and the variant if any."""
        label = f"{self.env_id}|{self.arch}|F{self.frame_stack}|{self.noise.label}"
        return f"{label}|{self.variant}" if self.variant else label

    @property
    def rollout_steps(self) -> int:
        """Steps in one PPO rollout (n_steps x n_envs): learning happens in whole rollouts."""
        return int(self.ppo.get("n_steps", SB3_N_STEPS)) * self.n_envs

    def eval_steps(self) -> list[int]:
        """Timesteps at which the run evaluates and checkpoints: ``eval_points`` roughly even
        points on whole-rollout boundaries, the last exactly at the budget."""
        rollout = self.rollout_steps
        points = {-(-(self.timesteps * i // self.eval_points) // rollout) * rollout for i in range(1, self.eval_points + 1)}
        points.add(self.timesteps)
        return sorted(p for p in points if 0 < p <= self.timesteps)
