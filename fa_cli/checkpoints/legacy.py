"""Format-1 checkpoints (pickles) converted to format 2 without running code from them.

A format-1 blob held ``model.zip`` (SB3's ``model.save``, whose data section holds
cloudpickled objects), ``vecnormalize.pkl`` and ``rng.pkl``. :func:`convert_legacy` reads them
with an unpickler that knows only a whitelist of plain types (any other class becomes an inert
stand-in) and writes the same state in :mod:`fa_cli.checkpoints.format`; the database migration
0003 runs :func:`convert_legacy_checkpoints` over every stored one.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Connection, LargeBinary, cast, column, select, update
from sqlalchemy import table as sa_table

from fa_cli.checkpoints.format import (
    FORMAT,
    PPO_COUNTERS,
    checkpoint_name,
    is_legacy,
    load_tensors,
    plain,
    rng_parts,
    write,
)
from fa_cli.errors import CheckpointError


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
        where = checkpoint_name(job_id, step)
        if "model.zip" not in names:
            raise CheckpointError(f"{where} is not in the old format (no model.zip)")
        try:
            with zipfile.ZipFile(io.BytesIO(outer.read("model.zip"))) as model_zip:
                parameters = {
                    "policy": load_tensors(model_zip.read("policy.pth")),
                    "policy.optimizer": load_tensors(model_zip.read("policy.optimizer.pth")),
                }
                data = json.loads(model_zip.read("data"))
            counters = {name: data[name] for name in PPO_COUNTERS
                        if isinstance(data.get(name), int | float) and not isinstance(data.get(name), bool)}
            counters["num_timesteps"] = step
            rng = _restricted_load(outer.read("rng.pkl"), where, "rng.pkl")
            if not isinstance(rng, dict) or not {"python", "numpy", "torch"} <= set(rng):
                raise CheckpointError(f"{where}: rng.pkl does not hold the three RNG states")
            scalars, rng_tensors = rng_parts(rng["python"], rng["numpy"], rng["torch"])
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
    state = {"format": FORMAT, "step": step, "job_id": job_id, "attempt": attempt, "ppo": plain(counters),
             "rng": scalars, "converted_from": 1}
    return write(state, parameters, rng_tensors, normalization)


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
                where = checkpoint_name(row.job_id, row.timestep)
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
