"""Checkpoints: their format, the SQL that stores them, and where a job resumes.

A checkpoint is a zip blob in the ``checkpoints`` table, checked by its SHA-256,
and nothing in it is code: reading one runs nothing from the database, however
it was made (the same idea as SB3's ``common/save_util.py``, which keeps the
file format apart from the algorithm). Format 2 holds:

``state.json``
    ``format``, ``step``, ``job_id``, ``attempt``; PPO's counters (``num_timesteps``,
    ``_n_updates``, ``_episode_num``, ...); SB3's window of recent episodes
    (``ep_info_buffer``, as columns); the scalar parts of the RNG states.
``policy.pt``
    ``{"policy": state_dict, "policy.optimizer": state_dict}`` (what SB3's
    ``get_parameters`` gives), read with ``torch.load(weights_only=True)``.
``vecnormalize.pt``
    only when the job normalizes: ``obs_rms`` and ``ret_rms`` mean, var and count
    as float64 tensors (read the same way).
``rng.pt``
    Python's and NumPy's Mersenne Twister keys and torch's RNG state as tensors.

The model is not stored: it is rebuilt from the job's config
(:func:`build_model`) and the state loaded into it, so a checkpoint names no
class. What is left out is what a resume never reads: the last observation (a
resume starts fresh episodes) and the hyperparameters (the job's config has
them). A converted old checkpoint lacks the episode window too (SB3 kept it
cloudpickled).

Format 1 (fa until this module): ``model.zip`` (SB3's ``model.save``, whose data
section holds cloudpickled objects), ``vecnormalize.pkl`` and ``rng.pkl``. It is
refused when read; :func:`convert_legacy` turns one into format 2 without
running code from it (the database migration does so for every stored one).

Nothing here imports torch, NumPy or SB3 at module level: :mod:`fa_cli.queue`
stores checkpoints through this module, and commands that never train must not
pay for torch.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import random
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, LargeBinary, cast, column, delete, func, insert, literal, select, update
from sqlalchemy import table as sa_table

from fa_cli.config import FaError, JobConfig
from fa_cli.store import Checkpoint, Store

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv

FORMAT = 2
KEEP_CHECKPOINTS = 2  # while running: the latest, plus one to fall back on if the latest is unreadable
UPGRADE_HINT = "`fa upgrade` converts such checkpoints (and names any it cannot)"
# PPO's attributes that a resume carries over (SB3's load restores them from its data section).
PPO_COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_num_timesteps_at_start", "_total_timesteps",
                "_current_progress_remaining")


class CheckpointError(FaError, RuntimeError):
    """A checkpoint cannot be read; the message names the job and step."""


class CheckpointMissing(CheckpointError):
    """No checkpoint at that step (pruned by a running worker, say)."""


class LegacyCheckpointError(CheckpointError):
    """A format-1 checkpoint (pickles): not read; the message says how to convert it."""


def _where(job_id: int, step: int) -> str:
    return f"checkpoint of job {job_id} at step {step}"


# --- the model a checkpoint restores into ----------------------------------------------------


def build_model(config: JobConfig, venv: VecEnv) -> PPO:
    """A fresh PPO for the job: preset hyperparameters, the arch's policy, seeded.

    A fresh start and a restore build the same model; a restore then loads the state.
    """
    from stable_baselines3 import PPO

    from fa_cli.nets import clip_each_module, policy_for

    ppo_kwargs = dict(config.ppo)
    policy, policy_kwargs = policy_for(
        config.arch, ppo_kwargs.pop("policy_kwargs", {}), config.arch_kwargs, config.attention_in, config.frame_stack
    )
    model = PPO(policy, venv, policy_kwargs=policy_kwargs, seed=config.seed, device="cpu", verbose=0, **ppo_kwargs)
    if config.grad_clip == "per_module":
        clip_each_module(model)
    return model


# --- the codec ------------------------------------------------------------------------------


@dataclass
class LoadedCheckpoint:
    """A checkpoint read back: plain data and tensors, nothing that ran code to appear."""

    step: int
    state: dict[str, Any]  # state.json
    parameters: dict[str, Any]  # for PPO.set_parameters: "policy", "policy.optimizer"
    vecnormalize: Any | None  # an object with obs_rms and ret_rms (SB3 RunningMeanStd), or None
    rng: dict[str, Any]  # "python", "numpy", "torch": what random/np.random/torch setstate take


def _save_tensors(value: Any) -> bytes:
    import torch

    buffer = io.BytesIO()
    torch.save(value, buffer)
    return buffer.getvalue()


def _load_tensors(data: bytes) -> Any:
    import torch

    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _rms_tensors(rms: Any) -> dict[str, Any]:
    import numpy as np
    import torch

    return {
        "mean": torch.from_numpy(np.array(rms.mean, dtype=np.float64)),
        "var": torch.from_numpy(np.array(rms.var, dtype=np.float64)),
        "count": torch.tensor(float(rms.count), dtype=torch.float64),
    }


def _rng_parts(python: tuple, numpy_state: tuple, torch_state: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """(state.json's rng entry, rng.pt's tensors) from the three RNG states."""
    import numpy as np
    import torch

    version, key, gauss_next = python
    name, mt_key, pos, has_gauss, cached = numpy_state
    if name != "MT19937":
        raise ValueError(f"NumPy's global RNG is {name}, not MT19937")
    scalars = {
        "python_version": int(version),
        "python_gauss_next": None if gauss_next is None else float(gauss_next),
        "numpy_pos": int(pos),
        "numpy_has_gauss": int(has_gauss),
        "numpy_cached_gaussian": float(cached),
    }
    tensors = {  # the 32-bit Mersenne Twister words, stored bit for bit as int32
        "python": torch.from_numpy(np.asarray(key, dtype=np.uint32).view(np.int32).copy()),
        "numpy": torch.from_numpy(np.asarray(mt_key, dtype=np.uint32).view(np.int32).copy()),
        "torch": torch.as_tensor(torch_state, dtype=torch.uint8).clone(),
    }
    return scalars, tensors


def _write(state: dict[str, Any], parameters: dict[str, Any], rng_tensors: dict[str, Any],
           normalization: dict[str, Any] | None) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        # Weights barely compress; only the JSON is deflated.
        archive.writestr("state.json", json.dumps(state, separators=(",", ":")), compress_type=zipfile.ZIP_DEFLATED)
        archive.writestr("policy.pt", _save_tensors(parameters))
        if normalization is not None:
            archive.writestr("vecnormalize.pt", _save_tensors(normalization))
        archive.writestr("rng.pt", _save_tensors(rng_tensors))
    return buffer.getvalue()


def pack_checkpoint(model: PPO, venv: VecEnv, *, step: int, job_id: int, attempt: int) -> bytes:
    """Everything a resume needs, as one zip blob (format 2: no pickle).

    ``step`` is recorded as PPO's ``num_timesteps``: a stop mid-rollout resumes
    from the last whole rollout.
    """
    import numpy as np
    import torch

    from fa_cli.envs import find_vecnormalize

    counters: dict[str, Any] = {name: getattr(model, name) for name in PPO_COUNTERS}
    counters["num_timesteps"] = step
    scalars, rng_tensors = _rng_parts(random.getstate(), np.random.get_state(), torch.get_rng_state())
    normalizer = find_vecnormalize(venv)
    normalization = None
    if normalizer is not None:
        normalization = {"obs_rms": _rms_tensors(normalizer.obs_rms), "ret_rms": _rms_tensors(normalizer.ret_rms)}
    state = {"format": FORMAT, "step": step, "job_id": job_id, "attempt": attempt, "ppo": _plain(counters), "rng": scalars}
    episodes = _episode_columns(model.ep_info_buffer)
    if episodes is not None:
        state["ep_info_buffer"] = episodes
    return _write(state, model.get_parameters(), rng_tensors, normalization)


def _episode_columns(buffer: Any) -> dict[str, list[float]] | None:
    """SB3's window of recent episodes (Monitor's ``r``, ``l``, ``t``) as columns, for the
    ``rollout/ep_rew_mean`` and ``ep_len_mean`` it reports after a resume."""
    if not buffer:
        return None
    return {key: [float(e[key]) for e in buffer] for key in ("r", "l", "t")}


def _plain(counters: dict[str, Any]) -> dict[str, Any]:
    return {k: (float(v) if isinstance(v, float) else int(v)) for k, v in counters.items() if v is not None}


@dataclass
class _Normalization:
    obs_rms: Any
    ret_rms: Any


def _rms_from(tensors: dict[str, Any]) -> Any:
    import numpy as np
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    mean = tensors["mean"].numpy().astype(np.float64)
    rms = RunningMeanStd(shape=mean.shape)
    rms.mean, rms.var, rms.count = mean, tensors["var"].numpy().astype(np.float64), float(tensors["count"])
    return rms


def _rng_from(scalars: dict[str, Any], tensors: dict[str, Any]) -> dict[str, Any]:
    import numpy as np
    import torch

    python_key = tuple(int(x) for x in tensors["python"].numpy().view(np.uint32))
    return {
        "python": (int(scalars["python_version"]), python_key, scalars["python_gauss_next"]),
        "numpy": ("MT19937", tensors["numpy"].numpy().view(np.uint32).copy(), int(scalars["numpy_pos"]),
                  int(scalars["numpy_has_gauss"]), float(scalars["numpy_cached_gaussian"])),
        "torch": tensors["torch"].to(torch.uint8),
    }


def is_legacy(blob: bytes) -> bool:
    """Whether ``blob`` is a format-1 checkpoint (a zip holding SB3's ``model.zip``)."""
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as archive:
            return "model.zip" in archive.namelist()
    except (zipfile.BadZipFile, ValueError, OSError):
        return False


def unpack_checkpoint(blob: bytes, sha256: str, *, job_id: int, step: int) -> LoadedCheckpoint:
    """Check and open a checkpoint blob without running code from it.

    :raises LegacyCheckpointError: a format-1 (pickle) checkpoint, not read
    :raises CheckpointError: corrupt, truncated, or not a checkpoint fa can read
    """
    where = _where(job_id, step)
    if not isinstance(blob, bytes) or hashlib.sha256(blob).hexdigest() != sha256:
        raise CheckpointError(f"{where} is corrupt (checksum mismatch)")
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as archive:
            names = set(archive.namelist())
            if "model.zip" in names:
                raise LegacyCheckpointError(
                    f"{where} is in the old format that holds pickles, which fa no longer reads "
                    f"(a pickle can run code): {UPGRADE_HINT}"
                )
            state = json.loads(archive.read("state.json"))
            if not isinstance(state, dict) or state.get("format") != FORMAT:
                found = state.get("format") if isinstance(state, dict) else None
                raise CheckpointError(f"{where} has format {found!r}; this fa reads format {FORMAT}")
            if int(state["step"]) != step:
                raise CheckpointError(f"{where} holds the state of step {state['step']}")
            parameters = _load_tensors(archive.read("policy.pt"))
            normalization = None
            if "vecnormalize.pt" in names:
                saved = _load_tensors(archive.read("vecnormalize.pt"))
                normalization = _Normalization(_rms_from(saved["obs_rms"]), _rms_from(saved["ret_rms"]))
            rng = _rng_from(state["rng"], _load_tensors(archive.read("rng.pt")))
    except CheckpointError:
        raise
    except Exception as exc:  # a bad zip, missing member, refused global, truncated tensor file...
        reason = " ".join(str(exc).split())[:300]
        raise CheckpointError(f"{where} is unreadable: {type(exc).__name__}: {reason}") from None
    if not isinstance(parameters, dict) or not {"policy", "policy.optimizer"} <= set(parameters):
        raise CheckpointError(f"{where} is unreadable: policy.pt lacks the policy or its optimizer")
    return LoadedCheckpoint(step=step, state=state, parameters=parameters, vecnormalize=normalization, rng=rng)


def restore_normalization(venv: VecEnv, saved: Any | None) -> None:
    """Put saved VecNormalize statistics into the matching wrapper of ``venv``."""
    from fa_cli.envs import find_vecnormalize

    normalizer = find_vecnormalize(venv)
    if normalizer is not None and saved is not None:
        normalizer.obs_rms = saved.obs_rms
        normalizer.ret_rms = saved.ret_rms


def load_model(checkpoint: LoadedCheckpoint, venv: VecEnv, config: JobConfig) -> PPO:
    """The job's PPO rebuilt from its config, bound to ``venv``, with the checkpoint's
    weights, optimizer state and counters (and the normalization statistics restored).

    Like SB3's ``PPO.load``, building reseeds the global RNGs and the env with the
    job's seed; :func:`restore_rng` puts the saved RNG states back afterwards.
    """
    restore_normalization(venv, checkpoint.vecnormalize)
    model = build_model(config, venv)
    model.set_parameters(checkpoint.parameters, exact_match=True, device="cpu")
    for name, value in checkpoint.state.get("ppo", {}).items():
        if name in PPO_COUNTERS:
            setattr(model, name, value)
    model.num_timesteps = checkpoint.step
    episodes = checkpoint.state.get("ep_info_buffer")
    if isinstance(episodes, dict):  # learn(reset_num_timesteps=False) keeps a buffer that is there
        from collections import deque

        r, lengths, t = (list(episodes.get(k, [])) for k in ("r", "l", "t"))
        window = [{"r": float(a), "l": int(b), "t": float(c)} for a, b, c in zip(r, lengths, t, strict=False)]
        model.ep_info_buffer = deque(window, maxlen=model._stats_window_size)
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    return model


def restore_rng(checkpoint: LoadedCheckpoint) -> None:
    """Set Python's, NumPy's and torch's global RNGs to the checkpoint's states."""
    import numpy as np
    import torch

    random.setstate(checkpoint.rng["python"])
    np.random.set_state(checkpoint.rng["numpy"])
    torch.set_rng_state(checkpoint.rng["torch"])


# --- format 1: converted without running it -------------------------------------------------


class _Opaque:
    """Stands for a class a legacy pickle names that fa never needs to run (VecNormalize,
    RunningMeanStd, gymnasium spaces, NumPy generators): it keeps what it is given."""

    fa_name = "?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.fa_args = args

    def __setstate__(self, state: Any) -> None:
        self.fa_state = state

    def get(self, key: str) -> Any:
        state = getattr(self, "fa_state", None)
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[0], dict):
            state = state[0]  # (dict, slots)
        if not isinstance(state, dict) or key not in state:
            raise ValueError(f"{self.fa_name} has no {key!r}")
        return state[key]


_OPAQUE: dict[tuple[str, str], type[_Opaque]] = {}


def _opaque(module: str, name: str) -> type[_Opaque]:
    if (module, name) not in _OPAQUE:
        _OPAQUE[module, name] = type(name, (_Opaque,), {"fa_name": f"{module}.{name}"})
    return _OPAQUE[module, name]


def _opaque_call(module: str, name: str) -> Callable[..., _Opaque]:
    def call(*args: Any, **kwargs: Any) -> _Opaque:
        return _opaque(module, name)(*args)

    return call


def _storage_from_bytes(data: bytes) -> Any:
    """torch pickles a tensor's storage as ``torch.storage._load_from_bytes(torch.save bytes)``;
    the bytes are read here with ``weights_only=True`` instead."""
    import torch

    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _legacy_globals() -> dict[tuple[str, str], Any]:
    """Everything a format-1 ``rng.pkl`` / ``vecnormalize.pkl`` may name, and what it gets instead."""
    import collections

    import numpy as np
    import torch._utils

    allowed: dict[tuple[str, str], Any] = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
    }
    try:
        from numpy._core import multiarray  # NumPy 2
    except ImportError:  # NumPy 1
        from numpy.core import multiarray
    for core in ("numpy.core.multiarray", "numpy._core.multiarray"):  # pickles from either spell it their way
        allowed[core, "_reconstruct"] = multiarray._reconstruct
        allowed[core, "scalar"] = multiarray.scalar
    for module, name in (
        ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"),
        ("stable_baselines3.common.running_mean_std", "RunningMeanStd"),
        ("gymnasium.spaces.box", "Box"),
        ("gymnasium.spaces.discrete", "Discrete"),
        ("gymnasium.spaces.dict", "Dict"),
        ("numpy.random._pcg64", "PCG64"),
        ("numpy.random._mt19937", "MT19937"),
        ("numpy.random.bit_generator", "SeedSequence"),
    ):
        allowed[module, name] = _opaque(module, name)
    for module, name in (
        ("numpy.random._pickle", "__generator_ctor"),
        ("numpy.random._pickle", "__bit_generator_ctor"),
        ("numpy.random._pickle", "__randomstate_ctor"),
        ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ):
        allowed[module, name] = _opaque_call(module, name)
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickles only plain data, arrays, tensors and the stand-ins of :func:`_legacy_globals`."""

    def __init__(self, data: bytes, where: str, member: str):
        super().__init__(io.BytesIO(data))
        self.where, self.member = where, member
        self.allowed = _legacy_globals()

    def find_class(self, module: str, name: str) -> Any:
        found = self.allowed.get((module, name))
        if found is None:
            raise CheckpointError(
                f"{self.where}: {self.member} names {module}.{name}, which fa does not load "
                "(a pickle can run code): refused, nothing in it was run"
            )
        return found

    def persistent_load(self, pid: Any) -> Any:
        raise CheckpointError(f"{self.where}: {self.member} uses persistent ids: refused")


def _restricted_load(data: bytes, where: str, member: str) -> Any:
    return _RestrictedUnpickler(data, where, member).load()


def _legacy_rms(value: Any, where: str) -> dict[str, Any]:
    import numpy as np
    import torch

    if not isinstance(value, _Opaque):
        raise CheckpointError(f"{where}: vecnormalize.pkl holds a {type(value).__name__} where a RunningMeanStd belongs")
    return {
        "mean": torch.from_numpy(np.array(value.get("mean"), dtype=np.float64)),
        "var": torch.from_numpy(np.array(value.get("var"), dtype=np.float64)),
        "count": torch.tensor(float(value.get("count")), dtype=torch.float64),
    }


def convert_legacy(blob: bytes) -> bytes:
    """A format-1 checkpoint as format 2, read without running code from it.

    SB3's ``policy.pth`` and ``policy.optimizer.pth`` are read with
    ``torch.load(weights_only=True)``, and of its ``data`` section only the plain
    JSON counters (its ``:serialized:`` cloudpickle entries are never decoded);
    ``rng.pkl`` and ``vecnormalize.pkl`` go through an unpickler that knows a short
    list of names (arrays, tensors, stand-ins that only keep their state) and
    refuses every other one.

    :raises CheckpointError: not a format-1 checkpoint, unreadable, or naming
        anything outside that list (the message says which)
    """
    try:
        outer = zipfile.ZipFile(io.BytesIO(blob))
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise CheckpointError(f"not a checkpoint (not a zip: {exc})") from None
    with outer:
        names = set(outer.namelist())
        try:
            meta = json.loads(outer.read("state.json"))
            job_id, step, attempt = int(meta["job_id"]), int(meta["step"]), int(meta.get("attempt", 0))
        except (KeyError, ValueError, TypeError) as exc:
            raise CheckpointError(f"not a readable checkpoint (state.json: {exc})") from None
        where = _where(job_id, step)
        if "model.zip" not in names:
            raise CheckpointError(f"{where} is not in the old format (no model.zip)")
        try:
            with zipfile.ZipFile(io.BytesIO(outer.read("model.zip"))) as model_zip:
                parameters = {
                    "policy": _load_tensors(model_zip.read("policy.pth")),
                    "policy.optimizer": _load_tensors(model_zip.read("policy.optimizer.pth")),
                }
                data = json.loads(model_zip.read("data"))
            counters = {name: data[name] for name in PPO_COUNTERS
                        if isinstance(data.get(name), int | float) and not isinstance(data.get(name), bool)}
            counters["num_timesteps"] = step
            rng = _restricted_load(outer.read("rng.pkl"), where, "rng.pkl")
            if not isinstance(rng, dict) or not {"python", "numpy", "torch"} <= set(rng):
                raise CheckpointError(f"{where}: rng.pkl does not hold the three RNG states")
            scalars, rng_tensors = _rng_parts(rng["python"], rng["numpy"], rng["torch"])
            normalization = None
            if "vecnormalize.pkl" in names:
                saved = _restricted_load(outer.read("vecnormalize.pkl"), where, "vecnormalize.pkl")
                if not isinstance(saved, _Opaque):
                    raise CheckpointError(f"{where}: vecnormalize.pkl does not hold a VecNormalize")
                normalization = {"obs_rms": _legacy_rms(saved.get("obs_rms"), where),
                                 "ret_rms": _legacy_rms(saved.get("ret_rms"), where)}
        except CheckpointError:
            raise
        except Exception as exc:  # a missing member, a refused tensor global, a truncated file...
            reason = " ".join(str(exc).split())[:300]
            raise CheckpointError(f"{where} cannot be converted: {type(exc).__name__}: {reason}") from None
    state = {"format": FORMAT, "step": step, "job_id": job_id, "attempt": attempt, "ppo": _plain(counters),
             "rng": scalars, "converted_from": 1}
    return _write(state, parameters, rng_tensors, normalization)


@dataclass
class Conversion:
    """What :func:`convert_legacy_checkpoints` did."""

    converted: int = 0
    bytes_before: int = 0
    bytes_after: int = 0
    failed: list[str] = field(default_factory=list)  # one line per blob left as it was


def convert_legacy_checkpoints(conn: Connection, *, batch: int = 16) -> Conversion:
    """Convert every format-1 blob in ``checkpoints`` in place (blob, size, sha256).

    Reads ``batch`` rows at a time, so memory holds a few blobs, not the table.
    A blob that cannot be converted safely is left as it was and named in
    ``failed`` (a resume then refuses it with one line). Runs in ``conn``'s
    transaction (the migration's).
    """
    # The table as this revision knows it (not the current model): only the columns used here.
    table = sa_table("checkpoints", column("id"), column("job_id"), column("timestep"), column("size"),
                     column("sha256"), column("blob", LargeBinary))
    done = Conversion()
    last_id = 0
    while True:
        rows = conn.execute(
            select(table.c.id, table.c.job_id, table.c.timestep, cast(table.c.blob, LargeBinary).label("blob"))
            .where(table.c.id > last_id)
            .order_by(table.c.id)
            .limit(batch)
        ).all()
        if not rows:
            return done
        last_id = rows[-1].id
        for row in rows:
            blob = bytes(row.blob) if row.blob is not None else b""
            if not is_legacy(blob):
                continue
            try:
                new = convert_legacy(blob)
            except CheckpointError as exc:
                where = _where(row.job_id, row.timestep)
                done.failed.append(str(exc) if str(exc).startswith(where) else f"{where}: {exc}")
                continue
            conn.execute(
                update(table)
                .where(table.c.id == row.id)
                .values(blob=new, size=len(new), sha256=hashlib.sha256(new).hexdigest())
            )
            done.converted += 1
            done.bytes_before += len(blob)
            done.bytes_after += len(new)


# --- the SQL --------------------------------------------------------------------------------


def insert_checkpoint(conn: Connection, *, job_id: int, step: int, attempt: int, final: bool, blob: bytes) -> None:
    """Store ``blob`` as the job's checkpoint at ``step`` (replacing one there) and prune
    older ones beyond :data:`KEEP_CHECKPOINTS`; a finished job keeps only its final one.

    Runs in the caller's transaction, so progress and checkpoint land together.
    """
    conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.timestep == step))
    conn.execute(
        insert(Checkpoint).values(
            job_id=job_id,
            timestep=step,
            attempt=attempt,
            final=final,
            size=len(blob),
            sha256=hashlib.sha256(blob).hexdigest(),
            blob=blob,
        )
    )
    keep = (
        select(Checkpoint.id)
        .where(Checkpoint.job_id == job_id)
        .order_by(Checkpoint.timestep.desc())
        .limit(1 if final else KEEP_CHECKPOINTS)
    )
    conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.id.not_in(keep.scalar_subquery())))


def checkpoint_steps(store: Store, job_id: int) -> list[int]:
    """Steps of the job's stored checkpoints, newest first."""
    with store.read() as conn:
        return list(
            conn.execute(
                select(Checkpoint.timestep).where(Checkpoint.job_id == job_id).order_by(Checkpoint.timestep.desc())
            ).scalars()
        )


def load_checkpoint(store: Store, job_id: int, step: int) -> tuple[bytes, str]:
    """The checkpoint blob at ``step`` and its recorded SHA-256.

    The blob is read as bytes whatever its stored type (a TEXT value in SQLite
    would otherwise fail to decode, or decode to a string).

    :raises CheckpointMissing: no checkpoint at ``step``
    :raises CheckpointError: the value is not a blob (changed by hand): treated as corrupt
    """
    kind = func.typeof(Checkpoint.blob) if store.is_sqlite else literal("blob")
    with store.read() as conn:
        row = conn.execute(
            select(cast(Checkpoint.blob, LargeBinary).label("blob"), Checkpoint.sha256, kind.label("kind"))
            .where(Checkpoint.job_id == job_id, Checkpoint.timestep == step)
        ).first()
    if row is None:
        raise CheckpointMissing(f"job {job_id} has no checkpoint at step {step}")
    if row.kind != "blob" or row.blob is None:
        raise CheckpointError(f"{_where(job_id, step)} is corrupt (stored as {row.kind}, not as a blob)")
    return bytes(row.blob), str(row.sha256)


def drop_checkpoint(store: Store, job_id: int, step: int) -> None:
    """Remove an unreadable checkpoint so that nothing tries it again."""
    with store.write() as conn:
        conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.timestep == step))


# --- where a job resumes --------------------------------------------------------------------


@dataclass
class ResumePoint:
    """The checkpoint a claimed job resumes from (None: from scratch) and what was skipped."""

    checkpoint: LoadedCheckpoint | None
    skipped: list[str] = field(default_factory=list)  # one line per unreadable checkpoint, dropped

    @property
    def step(self) -> int:
        return self.checkpoint.step if self.checkpoint is not None else 0

    def notice(self) -> str | None:
        """One line for the worker's log when a checkpoint was skipped, naming the one used."""
        if not self.skipped:
            return None
        used = (f"resuming from the checkpoint at step {self.step}" if self.checkpoint is not None
                else "no readable checkpoint left: starting from scratch")
        return f"{'; '.join(self.skipped)} (dropped); {used}"


def resume_point(store: Store, job_id: int, durable_step: int | None) -> ResumePoint:
    """The newest readable checkpoint at or before the job's durable progress.

    An unreadable one (checksum, truncation, wrong stored type) is dropped and the
    previous one tried. A format-1 one is refused, not dropped.

    :param durable_step: the job's ``checkpoint_step`` when claimed (None: none)
    :raises LegacyCheckpointError: the checkpoint to resume from holds pickles
    """
    point = ResumePoint(None)
    if durable_step is None:
        return point
    for step in checkpoint_steps(store, job_id):
        if step > durable_step:
            continue
        try:
            blob, sha = load_checkpoint(store, job_id, step)
            point.checkpoint = unpack_checkpoint(blob, sha, job_id=job_id, step=step)
            return point
        except LegacyCheckpointError:
            raise
        except CheckpointMissing:
            continue
        except CheckpointError as exc:
            point.skipped.append(str(exc))
            drop_checkpoint(store, job_id, step)  # fall back to the previous one
    return point
