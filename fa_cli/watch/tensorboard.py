"""``fa tensorboard``: TensorBoard event files from the database, once or following live.

One TensorBoard run (a folder under ``--out``) per job, named so a person can
read it: ``<phase>/<env>_<arch>_F<stack>_<noise>_s<seed>_job<id>``, e.g.
``paper-noise/LunarLander_frame_attention_F4_uniform-20_s0_job17``. A run holds

- the job's hyperparameters (the HParams tab: env, arch, stack, noise, seed,
  budget and every PPO and attention setting, flattened to ``ppo.learning_rate``...);
- ``eval/mean_return``, ``eval/min_return``, ``eval/max_return``,
  ``eval/mean_length`` at each eval point; ``behaviour/<key>`` (LunarLander
  ``landed`` and ``fuel``, Ant ``forward_distance`` and ``forward_speed``);
  ``attention/<key>`` (``real_to_noisy``, ``noisy_to_noisy``, ``uniform_share``,
  ``noise_share``, ``entropy``, ``max_entropy``) and per head
  ``attention/<key>_head<i>`` for attention archs;
- ``episode/return`` and ``episode/length``: the training episodes at the step
  they ended (the mean where several envs ended one at the same step);
- every PPO diagnostic SB3 logged, under SB3's own names (``train/approx_kl``,
  ``train/clip_fraction``, ``rollout/ep_rew_mean``, ``time/fps``, ...) at the
  step of its update.

TensorBoard stores scalars as float32, so a value reads back as the database's
value rounded to float32.

The export is incremental. ``<out>/.fa-tensorboard.json`` remembers per job
which metrics rows (id and attempt) were written and the last step written per
tag; a later run (or each ``--follow`` pass) writes only the rows that are new,
and of those only steps past the tag's last written step, so a run never gets a
duplicate or a step going backwards. A resume from an older checkpoint than the
newest (the newest was unreadable) deletes the rows past it and writes new ones
for the same steps; the export notices the vanished rows and writes that job's
run again from scratch (its old event files deleted), so the event files hold
exactly what the database holds. The command only reads the database.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import math
import os
import socket
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from fa_cli import records
from fa_cli.config import JobConfig
from fa_cli.db.engine import Store
from fa_cli.db.models import Job, Metric
from fa_cli.errors import ExportError, FilterError
from fa_cli.planning.filters import Filters, parse_filters
from fa_cli.stages import ProgressCallback, tell
from fa_cli.untrusted import safe_name
from fa_cli.watch.status import short_condition

STATE_FILE = ".fa-tensorboard.json"
LOCK_FILE = ".fa-tensorboard.lock"
STATE_VERSION = 1
EVENT_PREFIX = "events.out.tfevents."
FOLLOW_SECONDS = 5.0
# Attention summary entries written as one scalar each; ``<key>_by_head`` lists become one per head.
ATTENTION_KEYS = ("real_to_noisy", "noisy_to_noisy", "uniform_share", "noise_share", "entropy", "max_entropy")
ATTENTION_HEAD_KEYS = ("real_to_noisy_by_head", "noisy_to_noisy_by_head", "entropy_by_head")


Point = tuple[str, int, float]  # (tag, step, value)


# --- what a metrics row becomes ------------------------------------------------------------


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def row_points(kind: str, timestep: int, value: float, data: dict[str, Any] | None) -> list[Point]:
    """The scalars of one metrics row (:mod:`fa_cli.records`), as ``(tag, step, value)``.

    Unknown kinds and non-finite values give nothing.
    """
    data = data or {}
    points: list[Point] = []

    def add(tag: str, step: int, number: Any) -> None:
        number = _number(number)
        if number is not None:
            points.append((tag, int(step), number))

    if kind == records.EVAL:
        add("eval/mean_return", timestep, value)
        returns = [r for r in (data.get("returns") or []) if _number(r) is not None]
        if returns:
            add("eval/min_return", timestep, min(returns))
            add("eval/max_return", timestep, max(returns))
        lengths = data.get("lengths") or []
        if lengths:
            add("eval/mean_length", timestep, sum(lengths) / len(lengths))
        for key, number in sorted((data.get("behaviour") or {}).items()):
            add(f"behaviour/{key}", timestep, number)
        attention = data.get("attention") or {}
        for key in ATTENTION_KEYS:
            add(f"attention/{key}", timestep, attention.get(key))
        for key in ATTENTION_HEAD_KEYS:
            for head, number in enumerate(attention.get(key) or []):
                add(f"attention/{key.removesuffix('_by_head')}_head{head}", timestep, number)
    elif kind == records.EPISODES:
        # Several envs can end an episode at the same step: one point per step, their mean.
        by_step: dict[int, list[tuple[float, int]]] = defaultdict(list)
        for t, r, n in records.expand_episodes(data):
            by_step[int(t)].append((float(r), int(n)))
        for t in sorted(by_step):
            episodes = by_step[t]
            add("episode/return", t, sum(r for r, _ in episodes) / len(episodes))
            add("episode/length", t, sum(n for _, n in episodes) / len(episodes))
    elif kind == records.PPO:
        for t, values in records.expand_ppo(data):
            for key in sorted(values):
                add(key, t, values[key])
    return points


def run_name(phase: str, condition: str, seed: int, job_id: int) -> str:
    """``tiny/LunarLander_mlp_F2_uniform-4_s0_job1``: the TensorBoard run (folder) of a job."""
    return f"{safe_name(phase)}/{safe_name(short_condition(condition).replace(' ', '_'))}_s{seed}_job{job_id}"


def hparams_of(job_id: int, config: dict[str, Any]) -> dict[str, bool | int | float | str]:
    """The job's settings for the HParams tab: top-level fields, noise, ``ppo.*`` and ``arch_kwargs.*`` flattened."""
    parsed = JobConfig.from_dict(config)
    values: dict[str, Any] = {
        "job": job_id, "phase": parsed.phase, "env": parsed.env_id, "arch": parsed.arch,
        "frame_stack": parsed.frame_stack, "noise": parsed.noise.label, "noise_type": parsed.noise.type,
        "noise_dims": parsed.noise.dims, "noise_mode": parsed.noise.mode, "seed": parsed.seed,
        "timesteps": parsed.timesteps, "n_envs": parsed.n_envs, "normalize": parsed.normalize,
        "attention_in": parsed.attention_in, "eval_points": parsed.eval_points, "eval_episodes": parsed.eval_episodes,
    }

    def flatten(prefix: str, table: dict[str, Any]) -> None:
        for key, value in sorted(table.items()):
            if isinstance(value, dict):
                flatten(f"{prefix}{key}.", value)
            else:
                values[f"{prefix}{key}"] = value

    flatten("ppo.", parsed.ppo)
    flatten("arch_kwargs.", parsed.arch_kwargs)
    out: dict[str, bool | int | float | str] = {}
    for key, value in values.items():
        if isinstance(value, (bool, str)):
            out[key] = value
        elif isinstance(value, (int, float)) and math.isfinite(value):
            out[key] = value
        else:  # lists (net_arch), None: as text
            out[key] = json.dumps(value)
    return out


# --- state: what was written -----------------------------------------------------------------


@dataclass
class RunState:
    """What was written for one job: its key (to notice another database), its run folder,
    the metrics rows written as ``[id, attempt]`` and the last step written per tag."""

    key: str
    run: str
    rows: list[list[int]] = field(default_factory=list)
    steps: dict[str, int] = field(default_factory=dict)

    @property
    def fingerprint(self) -> tuple[int, int]:
        """``(rows, sum of their attempts)``: equal to the database's count and sum for the job
        exactly when no row was added or removed (a rewritten row has a later attempt)."""
        return len(self.rows), sum(a for _, a in self.rows)


def _load_state(out: Path) -> dict[int, RunState]:
    path = out / STATE_FILE
    if not path.exists():
        return {}
    try:
        raw = json.loads(path.read_text())
        if raw.get("version") != STATE_VERSION:
            raise ValueError(f"version {raw.get('version')!r}")
        return {int(job_id): RunState(**entry) for job_id, entry in raw["jobs"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise ExportError(
            f"{path} is not an fa tensorboard state file ({exc}); delete it and the event files to export from scratch"
        ) from None


def _save_state(out: Path, db: str, state: dict[int, RunState]) -> None:
    payload = {
        "version": STATE_VERSION,
        "db": db,
        "jobs": {str(job_id): s.__dict__ for job_id, s in sorted(state.items())},
    }
    tmp = out / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(payload, separators=(",", ":")))
    os.replace(tmp, out / STATE_FILE)


# --- the writer ------------------------------------------------------------------------------


class _EventFile:
    """One event file, written as it is told: TensorBoard's record format (a length, its masked CRC,
    the serialized ``Event``, its CRC) through tensorboard's own ``RecordWriter``. No writer thread
    and no queue (a point handed to a thread cost more in locks than its write), and no torch."""

    _serial = itertools.count()

    def __init__(self, folder: Path):
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.summary.writer.record_writer import RecordWriter

        # The name TensorBoard's EventFileWriter gives: its second, host, process and a serial.
        name = f"{EVENT_PREFIX}{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}.{next(self._serial)}"
        self.path = folder / name
        self._records = RecordWriter(open(self.path, "ab"))  # noqa: SIM115 (closed by close())
        self._event = Event
        self.write(Event(wall_time=time.time(), file_version="brain.Event:2"))

    def write(self, event: Any) -> None:
        self._records.write(event.SerializeToString())

    def add_summary(self, summary: Any, step: int | None = None) -> None:
        event = self._event(wall_time=time.time(), summary=summary)
        if step is not None:
            event.step = int(step)
        self.write(event)

    def add_scalars(self, step: int, values: list[tuple[str, float]]) -> None:
        """All of one step's scalars in one event (TensorBoard reads them as one point per tag)."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        self.add_summary(Summary(value=[Summary.Value(tag=tag, simple_value=value) for tag, value in values]), step)

    def flush(self) -> None:
        self._records.flush()

    def close(self) -> None:
        self._records.close()


class _Writers:
    """One open event file per run, opened when the run first gets a point and kept for ``--follow``."""

    def __init__(self, out: Path):
        self.out = out
        self.open: dict[str, _EventFile] = {}

    def get(self, run: str) -> _EventFile:
        writer = self.open.get(run)
        if writer is None:
            folder = self.out / run
            folder.mkdir(parents=True, exist_ok=True)
            _after_existing_files(folder)
            writer = self.open[run] = _EventFile(folder)
        return writer

    def discard(self, run: str) -> None:
        """Close the run's writer and delete its event files (the run is written again)."""
        writer = self.open.pop(run, None)
        if writer is not None:
            writer.close()
        folder = self.out / run
        if folder.is_dir():
            for path in folder.iterdir():
                if path.name.startswith(EVENT_PREFIX) and path.is_file():
                    path.unlink()

    def flush(self) -> None:
        for writer in self.open.values():
            writer.flush()

    def close(self) -> None:
        for writer in self.open.values():
            writer.close()
        self.open.clear()


def _after_existing_files(folder: Path) -> None:
    """TensorBoard reads a run's event files in name order, and names start with the
    second they were made: wait until this second is past the newest file's, so a new
    file never sorts before one written earlier (two exports within a second)."""
    newest = 0
    for path in folder.glob(EVENT_PREFIX + "*"):
        with contextlib.suppress(ValueError, IndexError):
            newest = max(newest, int(path.name[len(EVENT_PREFIX):].split(".")[0]))
    while int(time.time()) <= newest:
        time.sleep(0.05)


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    with open(out / LOCK_FILE, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ExportError(f"another `fa tensorboard` is writing {out}; stop it or pass another --out") from None
        yield


# --- one pass ---------------------------------------------------------------------------------


@dataclass
class PassResult:
    """What one pass wrote: points, runs that got points, runs written again from scratch."""

    jobs: int = 0
    points: int = 0
    runs: list[str] = field(default_factory=list)
    rebuilt: list[str] = field(default_factory=list)


def _selected_jobs(conn: Any, filters: Filters) -> list[Any]:
    return conn.execute(
        select(Job.id, Job.key, Job.phase, Job.condition, Job.seed, Job.config, Job.created_at)
        .where(filters.clause())
        .order_by(Job.id)
    ).all()


class Exporter:
    """Writes the database's metrics into TensorBoard runs under ``out``, pass by pass.

    :param store: the database (only read)
    :param out: the folder ``tensorboard --logdir`` reads
    :param only: ``KEY=VALUE`` filters, as ``fa plan --only``
    """

    def __init__(self, store: Store, out: Path, only: Sequence[str] = ()):
        try:
            self.filters = parse_filters(only, option="--only")
        except FilterError as exc:
            raise ExportError(str(exc)) from None
        self.store, self.out = store, Path(out)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ExportError(f"cannot write to {self.out}: {exc.strerror or exc}; pass another --out") from None
        self.state = _load_state(self.out)
        self.writers = _Writers(self.out)

    def close(self) -> None:
        self.writers.close()

    def run_pass(self, progress: ProgressCallback | None = None) -> PassResult:
        """Write everything new since the last pass (one job after another, told to ``progress``); returns what was written."""
        result = PassResult()
        with self.store.read() as conn:
            jobs = _selected_jobs(conn, self.filters)
            result.jobs = len(jobs)
            ids = [j.id for j in jobs]
            counts = {
                job_id: (int(n), int(attempts or 0))
                for job_id, n, attempts in conn.execute(
                    select(Metric.job_id, func.count(), func.sum(Metric.attempt))
                    .where(Metric.job_id.in_(ids)).group_by(Metric.job_id)
                )
            } if ids else {}
            for done, job in enumerate(jobs):
                tell(progress, "writing event files", done, len(jobs))
                self._export_job(conn, job, counts.get(job.id, (0, 0)), result)
            tell(progress, "writing event files", len(jobs), len(jobs))
        self.writers.flush()  # the events first, then the state that says they were written
        _save_state(self.out, self.store.url, self.state)
        return result

    def _export_job(self, conn: Any, job: Any, fingerprint: tuple[int, int], result: PassResult) -> None:
        """Write one job's new metric rows (all of them again after a resume rewrote some).

        :param fingerprint: the job's (rows, sum of their attempts) now: unchanged means nothing to do
        """
        from tensorboard.plugins.hparams import summary_v2 as hp

        state = self.state.get(job.id)
        if state is not None and state.key != job.key:
            raise ExportError(
                f"{self.out} holds job {job.id} of another database (job key {state.key}, here {job.key}); "
                "pass another --out for this database"
            )
        if fingerprint == (state.fingerprint if state else (0, 0)):
            return  # nothing added, nothing removed
        present = conn.execute(
            select(Metric.id, Metric.attempt).where(Metric.job_id == job.id).order_by(Metric.id)
        ).all()
        present_pairs = {(int(i), int(a)) for i, a in present}
        written = {tuple(p) for p in state.rows} if state else set()
        rebuild = state is not None and not written <= present_pairs
        run = run_name(job.phase, job.condition, job.seed, job.id)
        if state is None or rebuild:
            if state is not None:
                self.writers.discard(state.run)
                result.rebuilt.append(state.run)
            self.writers.discard(run)  # event files left by an export whose state was lost
            state = self.state[job.id] = RunState(key=job.key, run=run)
            written = set()
            new_pairs = sorted(present_pairs)
            writer = self.writers.get(run)
            writer.add_summary(
                hp.hparams_pb(hparams_of(job.id, job.config), trial_id=run, start_time_secs=job.created_at)
            )
        else:
            new_pairs = sorted(present_pairs - written)
        if not new_pairs:
            state.rows = sorted([list(p) for p in present_pairs])
            return
        wanted = [i for i, _ in new_pairs]
        rows = conn.execute(
            select(Metric.id, Metric.attempt, Metric.kind, Metric.timestep, Metric.value, Metric.data)
            .where(Metric.job_id == job.id, Metric.id.in_(wanted))
            .order_by(Metric.timestep, Metric.id)
        ).all()
        count = self._write_points(self.writers.get(state.run), state,
                                   [p for r in rows for p in row_points(r.kind, r.timestep, r.value, r.data)])
        state.rows = sorted([list(p) for p in written | {(int(r.id), int(r.attempt)) for r in rows}])
        if count:
            result.points += count
            result.runs.append(state.run)


    @staticmethod
    def _write_points(writer: _EventFile, state: RunState, points: list[Point]) -> int:
        """Write ``points`` one event per step, in step order; returns how many were written.

        A tag's step at or before the last one written for it is left out: never a duplicate or a
        step going backwards; where rows give a tag twice at one step, the first row's value is the one written.
        """
        by_step: dict[int, dict[str, float]] = {}
        for tag, step, value in points:
            if step > state.steps.get(tag, -1):
                by_step.setdefault(step, {}).setdefault(tag, value)
        for step in sorted(by_step):
            writer.add_scalars(step, sorted(by_step[step].items()))
            for tag in by_step[step]:
                state.steps[tag] = max(step, state.steps.get(tag, -1))
        return sum(len(values) for values in by_step.values())


def export(store: Store, out: Path, *, only: Sequence[str] = (), progress: ProgressCallback | None = None) -> PassResult:
    """One pass: write what is new into ``out`` (see the module docstring); ``progress`` is told each job."""
    exporter = Exporter(store, out, only)
    with _locked(exporter.out):
        try:
            return exporter.run_pass(progress)
        finally:
            exporter.close()


def follow(
    store: Store,
    out: Path,
    *,
    only: Sequence[str] = (),
    interval: float = FOLLOW_SECONDS,
    on_pass: Callable[[PassResult], None] | None = None,
    passes: int | None = None,
) -> None:
    """Export, then again every ``interval`` seconds until interrupted (Ctrl-C) or ``passes`` passes.

    Writers stay open between passes, so a run gets one event file per ``follow``.
    """
    exporter = Exporter(store, out, only)
    with _locked(exporter.out):
        done = 0
        try:
            while True:
                result = exporter.run_pass()
                if on_pass is not None:
                    on_pass(result)
                done += 1
                if passes is not None and done >= passes:
                    return
                time.sleep(interval)
        finally:
            exporter.close()
