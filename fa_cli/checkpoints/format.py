"""The checkpoint format: a job's training state to a blob and back, running no code.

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
(:func:`fa_cli.training.agent.build_model`) and the state loaded into it, so a checkpoint names no
class. What is left out is what a resume never reads: the last observation (a
resume starts fresh episodes) and the hyperparameters (the job's config has
them). A converted old checkpoint lacks the episode window too (SB3 kept it
cloudpickled).

Format 1 (fa until this module): ``model.zip`` (SB3's ``model.save``, whose data
section holds cloudpickled objects), ``vecnormalize.pkl`` and ``rng.pkl``. It is
refused when read; :func:`fa_cli.checkpoints.legacy.convert_legacy` turns one into format 2 without
running code from it (the database migration does so for every stored one).

Nothing here imports torch, NumPy or SB3 at module level: :mod:`fa_cli.checkpoints.storage`
reads blobs through this module for the queue, and commands that never train must not
pay for torch. The rows are :mod:`fa_cli.checkpoints.storage`'s; building and loading the
model is :mod:`fa_cli.training.agent`'s.
"""

from __future__ import annotations

import hashlib
import io
import json
import random
import zipfile
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fa_cli.errors import CheckpointError, LegacyCheckpointError

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv

FORMAT = 2
# PPO's attributes that a resume carries over (SB3's load restores them from its data section).
PPO_COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_num_timesteps_at_start", "_total_timesteps",
                "_current_progress_remaining")


def checkpoint_name(job_id: int, step: int) -> str:
    """How messages name a checkpoint: ``checkpoint of job 3 at step 256``."""
    return f"checkpoint of job {job_id} at step {step}"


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


def load_tensors(data: bytes) -> Any:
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


def rng_parts(python: tuple, numpy_state: tuple, torch_state: Any) -> tuple[dict[str, Any], dict[str, Any]]:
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


def write(state: dict[str, Any], parameters: dict[str, Any], rng_tensors: dict[str, Any],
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
    scalars, rng_tensors = rng_parts(random.getstate(), np.random.get_state(), torch.get_rng_state())
    normalizer = find_vecnormalize(venv)
    normalization = None
    if normalizer is not None:
        normalization = {"obs_rms": _rms_tensors(normalizer.obs_rms), "ret_rms": _rms_tensors(normalizer.ret_rms)}
    state = {"format": FORMAT, "step": step, "job_id": job_id, "attempt": attempt, "ppo": plain(counters), "rng": scalars}
    episodes = _episode_columns(model.ep_info_buffer)
    if episodes is not None:
        state["ep_info_buffer"] = episodes
    return write(state, model.get_parameters(), rng_tensors, normalization)


def _episode_columns(buffer: Any) -> dict[str, list[float]] | None:
    """SB3's window of recent episodes (Monitor's ``r``, ``l``, ``t``) as columns, for the
    ``rollout/ep_rew_mean`` and ``ep_len_mean`` it reports after a resume."""
    if not buffer:
        return None
    return {key: [float(e[key]) for e in buffer] for key in ("r", "l", "t")}


def plain(counters: dict[str, Any]) -> dict[str, Any]:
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
    where = checkpoint_name(job_id, step)
    if not isinstance(blob, bytes) or hashlib.sha256(blob).hexdigest() != sha256:
        raise CheckpointError(f"{where} is corrupt (checksum mismatch)")
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as archive:
            names = set(archive.namelist())
            if "model.zip" in names:
                # Only a database at revision 0003 is read, and its upgrade converted every one it could.
                raise LegacyCheckpointError(
                    f"{where} is in the old format that holds pickles, which fa no longer reads "
                    "(a pickle can run code), and `fa upgrade` could not convert it"
                )
            state = json.loads(archive.read("state.json"))
            if not isinstance(state, dict) or state.get("format") != FORMAT:
                found = state.get("format") if isinstance(state, dict) else None
                raise CheckpointError(f"{where} has format {found!r}; this fa reads format {FORMAT}")
            if int(state["step"]) != step:
                raise CheckpointError(f"{where} holds the state of step {state['step']}")
            parameters = load_tensors(archive.read("policy.pt"))
            normalization = None
            if "vecnormalize.pt" in names:
                saved = load_tensors(archive.read("vecnormalize.pt"))
                normalization = _Normalization(_rms_from(saved["obs_rms"]), _rms_from(saved["ret_rms"]))
            rng = _rng_from(state["rng"], load_tensors(archive.read("rng.pt")))
    except CheckpointError:
        raise
    except Exception as exc:  # a bad zip, missing member, refused global, truncated tensor file...
        reason = " ".join(str(exc).split())[:300]
        raise CheckpointError(f"{where} is unreadable: {type(exc).__name__}: {reason}") from None
    if not isinstance(parameters, dict) or not {"policy", "policy.optimizer"} <= set(parameters):
        raise CheckpointError(f"{where} is unreadable: policy.pt lacks the policy or its optimizer")
    return LoadedCheckpoint(step=step, state=state, parameters=parameters, vecnormalize=normalization, rng=rng)

