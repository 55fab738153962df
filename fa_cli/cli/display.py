"""All of fa's rich output: the tables and lines the commands print, and ``fa work``'s live view.

The library returns data (:mod:`fa_cli.watch`, :mod:`fa_cli.workers`); only the CLI prints,
through these.
"""

from __future__ import annotations

import sys
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from fa_cli.states import JOB_STATES
from fa_cli.untrusted import plain, shown
from fa_cli.watch.progress import QueueProgress, eta_text, steps_text
from fa_cli.watch.status import short_condition
from fa_cli.workers.pool import WorkerEvents

SKIPPED_LINES = 10  # bad rows named one line each; the rest counted in one more


def print_skipped_rows(names: list[str], console: Console, *, listed_by: str) -> None:
    """One line per job row a reading command left out (``skipped job 7: steps_done 'abc' is not an integer``)."""
    for name in names[:SKIPPED_LINES]:
        console.print(Text("skipped ", style="yellow") + Text(plain(name, limit=None)), soft_wrap=True)
    if len(names) > SKIPPED_LINES:
        console.print(Text(f"skipped {len(names) - SKIPPED_LINES} more bad job rows ({listed_by} lists them all)",
                           style="yellow"), soft_wrap=True)
    if names:
        console.print(Text("(a bad row is a hand edit or another program's write: fix it in the database, or restore a backup)"),
                      soft_wrap=True)


def print_status(snapshot: dict[str, Any], console: Console) -> None:
    """Render a snapshot as rich tables."""
    print_skipped_rows(snapshot.get("skipped") or [], console, listed_by="`fa status --json`")
    if not snapshot["phases"]:
        console.print("no jobs yet: `fa plan SPEC` adds some")
        return
    console.print(progress_renderable(QueueProgress.from_dict(snapshot["progress"])))
    table = Table(title="jobs by phase")
    table.add_column("phase")
    for state in JOB_STATES:
        table.add_column(state, justify="right")
    for phase, states in snapshot["phases"].items():
        table.add_row(shown(phase), *(str(states[s]) for s in JOB_STATES))
    table.add_row("[bold]total", *(str(snapshot["totals"][s]) for s in JOB_STATES))
    console.print(table)
    if snapshot["running"]:
        running = Table(title="running")
        slurm = any(r.get("slurm") for r in snapshot["running"])
        for column in ("job", "run", "seed", "progress", "steps/s", "last eval", "attempt", "lease holder", "heartbeat",
                       *(("slurm job_task @ node",) if slurm else ())):
            running.add_column(column)
        for r in snapshot["running"]:
            beat = f"{r['heartbeat_age_s']:.0f}s ago" if r["heartbeat_age_s"] is not None else "-"
            if r["lease_expired"]:
                beat += " (lease expired: worker lost)"
            elif r.get("holder_dead"):
                beat += f" (presumed dead: {r['holder_dead']}; the next claim resumes it)"
            if r["cancel_requested"]:
                beat += " (cancelling)"
            running.add_row(
                str(r["id"]), shown(short_condition(r["condition"])), str(r["seed"]),
                f"{r['steps']:,}/{r['budget']:,} ({100 * r['steps'] / r['budget']:.0f}%)",
                f"{r['steps_per_second']:,.0f}" if r["steps_per_second"] else "-",
                f"{r['last_eval_return']:.1f}" if r["last_eval_return"] is not None else "-",
                f"{r['attempts']}/{r['max_attempts']}", shown(r["lease_owner"] or "-"), beat,
                *((shown(_slurm_cell(r.get("slurm"))),) if slurm else ()),
            )
        console.print(running)
    if snapshot["failed"]:
        failed = Table(title="failed (fa retry --failed queues them again)")
        for column in ("job", "run", "seed", "attempts", "error"):
            failed.add_column(column)
        for r in snapshot["failed"]:
            failed.add_row(str(r["id"]), shown(short_condition(r["condition"])), str(r["seed"]), str(r["attempts"]),
                           shown(r["error"]))
        console.print(failed)


def _slurm_cell(slurm: dict[str, Any] | None) -> str:
    if not slurm:
        return "-"
    task = f"{slurm['job']}_{slurm['array_task']}" if slurm["array_task"] is not None else slurm["job"]
    return f"{task} @ {slurm['node']}"


def print_logs(report: dict[str, Any], console: Console) -> None:
    """Render :func:`collect_logs`' account: a header, then each attempt and its log."""
    job = report["job"]
    console.print(
        f"[bold]job {job['id']}[/] ({shown(short_condition(job['condition']))} seed {job['seed']}, phase {shown(job['phase'])}): "
        f"{shown(job['status'])}, {job['steps']:,}/{job['budget']:,} steps, attempt {job['attempts']} of {job['max_attempts']}",
        highlight=False,
    )
    if not report["attempts"]:
        console.print("no attempt yet" + (f"; held by {shown(job['lease_owner'])}" if job["lease_owner"] else ""), highlight=False)
    for a in report["attempts"]:
        where = a["host"] or a["owner"].split("/")[0]
        slurm = a.get("slurm") or None
        if slurm:
            task = (f"{slurm['array_job_id']}_{slurm['array_task_id']}" if slurm.get("array_job_id") else slurm.get("job_id"))
            where += f", Slurm job {task}" + (f" (restart {slurm['restart_count']})" if slurm.get("restart_count") else "")
        steps = f"steps {a['start_step']:,} -> {a['end_step']:,}" if a["end_step"] is not None else f"from step {a['start_step']:,}"
        console.print(
            f"\n[bold]── attempt {a['attempt']}: {shown(a['outcome'] or '?')}[/] on {shown(where)}, {_when(a['started_at'])}"
            f"{_span(a['started_at'], a['ended_at'])}, {steps}",
            highlight=False, soft_wrap=True,
        )
        core = f"; attention: {a['attention_core']}" if a.get("attention_core") else ""
        console.print(f"worker {shown(a['owner'])}{shown(core)}", highlight=False)
        if slurm and slurm.get("log"):
            here = "" if Path(slurm["log"]).exists() else " (not on this machine)"
            console.print(f"Slurm log: {shown(slurm['log'])}{here}", highlight=False)
        if a["log"]:
            console.print(shown(a["log"], limit=None, one_line=False), highlight=False, soft_wrap=True)
        elif a["outcome"] == "lost":
            console.print("no log: the worker was killed or lost its lease before it could write one"
                          + (" (see the Slurm log)" if slurm and slurm.get("log") else ""), highlight=False)
        elif a["ended_at"] is None:
            console.print("still running: the log is written when the attempt ends", highlight=False)
    if job["status"] == "failed" and job["error"] and not any("Traceback" in (a["log"] or "") for a in report["attempts"]):
        console.print("\n[bold]── the job's last error[/]", highlight=False)
        console.print(shown(job["error"], limit=None, one_line=False), highlight=False, soft_wrap=True)


def progress_renderable(p: QueueProgress, width: int = 40) -> Group:
    """A rich progress bar of the steps, with the job counts and the ETA beside it."""
    grid = Table.grid(padding=(0, 1))
    grid.add_row(
        Text("queue", style="bold"),
        ProgressBar(total=max(p.steps_total, 1), completed=p.steps_done, width=width),
        Text(f"{100 * p.fraction:5.1f}% of {steps_text(p.steps_total)} steps"),
    )
    counts = Text(f"jobs: {p.done} done, {p.running} running, {p.queued} queued, ")
    counts.append(f"{p.failed} failed", style="red" if p.failed else "")
    counts.append(f" of {p.total}" + (f" ({p.cancelled} cancelled)" if p.cancelled else "") + "; ")
    counts.append(eta_text(p), style="cyan")
    return Group(grid, counts)


class LiveDisplay(WorkerEvents):
    """Per-worker state rendered as a rich table when stdout is a terminal, as lines otherwise."""

    def __init__(self, workers: int, console: Console, db_url: str | None = None):
        super().__init__(workers, db_url=db_url)
        self.console = console
        self.interactive = console.is_terminal
        self._live: Live | None = None

    def renderable(self) -> Any:
        progress = self.queue_progress()
        if progress is None:
            return self.table()
        return Group(self.table(), progress_renderable(progress))

    def live(self) -> Any:
        if self.interactive:
            self._live = Live(self.renderable(), console=self.console, refresh_per_second=2)
            return self._live
        return nullcontext()

    def refresh(self) -> None:
        if self._live is not None:
            self._live.update(self.renderable())

    def warn(self, line: str) -> None:
        self.say(f"[yellow]{line}[/]")

    def say(self, line: str) -> None:
        """One event, one line, stamped with the local time (so a long run's log says when)."""
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}"
        if self._live is not None:
            self._live.console.print(line, highlight=False)
        else:
            # soft_wrap: never wrapped, whatever the width (rich assumes 80 columns for a log file).
            self.console.print(line, highlight=False, soft_wrap=True)
            sys.stdout.flush()

    def table(self) -> Table:
        table = Table(title="fa work", expand=False)
        for column in ("worker", "job", "run", "steps", "steps/s", "ETA", "last eval"):
            table.add_column(column, justify="right" if column not in ("run",) else "left")
        for index, row in self.rows.items():
            if row.get("state") != "running":
                table.add_row(str(index), "-", row.get("state", ""), "", "", "", "")
                continue
            rate = row.get("rate")
            remaining = row["budget"] - row["steps"]
            eta = _duration(remaining / rate) if rate else "?"
            last = row.get("last_eval")
            table.add_row(
                str(index),
                str(row["job"]),
                row["label"],
                f"{row['steps']:,}/{row['budget']:,}",
                f"{rate:,.0f}" if rate else "?",
                eta,
                f"{last:.1f}" if last is not None else "-",
            )
        return table


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


def _when(epoch: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(epoch)) if epoch is not None else "-"


def _span(start: float | None, end: float | None) -> str:
    if start is None or end is None:
        return ""
    seconds = int(end - start)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f" ({hours}h{minutes:02d}m)" if hours else f" ({minutes}m{secs:02d}s)"
