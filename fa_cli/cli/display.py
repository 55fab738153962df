"""All of fa's rich output: the tables and lines the commands print, and ``fa work``'s live view.

The library returns data (:mod:`fa_cli.watch`, :mod:`fa_cli.workers`); only the CLI prints,
through these.
"""

from __future__ import annotations

import sys
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich import box
from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from fa_cli.states import JOB_STATES
from fa_cli.untrusted import mask_password, plain, shown
from fa_cli.watch.progress import QueueProgress, eta_text, progress_line, steps_text
from fa_cli.watch.status import compact_condition, compact_label, short_condition
from fa_cli.workers.pool import WorkerEvents

if TYPE_CHECKING:
    from fa_cli.report import ReportResult

# Below this many columns the tables switch to their compact layout (short labels, fewer columns).
COMPACT_BELOW = 100
VERDICT_STYLES = {"supported": "green", "contradicted": "red", "inconclusive": "yellow", "not testable": "dim"}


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


def layout(console: Console) -> str:
    """``plain`` when stdout is not a terminal (a pipe, a file), else ``compact`` below
    :data:`COMPACT_BELOW` columns and ``wide`` from it."""
    if not console.is_terminal:
        return "plain"
    return "compact" if console.width < COMPACT_BELOW else "wide"


def cell(value: Any) -> str:
    """Text from the database for a ``Text`` cell or a plain line: no control characters, no password,
    no 10 MB run; markup is not escaped (``Text`` prints it as written)."""
    return plain(mask_password(str(value)) if value is not None else "", one_line=True)


def plain_lines(headers: list[str], rows: list[list[str]]) -> list[str]:
    """A table as aligned plain text (two spaces between columns; no box, no colour, never cut)."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]
    return ["  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in [headers, *rows]]


def print_plain(console: Console, lines: list[str]) -> None:
    """Lines as they are: no markup, no highlighting, never wrapped (a pipe has no width)."""
    for line in lines:
        console.print(Text(line), soft_wrap=True, highlight=False)


def _fixed_column(table: Table, header: str, cells: list[str], justify: Any = "right") -> None:
    """A column that is never wrapped or cut: as wide as its header and its widest cell."""
    table.add_column(header, justify=justify, no_wrap=True, min_width=max([len(header), *map(len, cells)]))


def print_status(snapshot: dict[str, Any], console: Console) -> None:
    """Render a snapshot: rich tables on a terminal (compact below 100 columns), plain text otherwise."""
    print_skipped_rows(snapshot.get("skipped") or [], console, listed_by="`fa status --json`")
    if not snapshot["phases"]:
        console.print("no jobs yet: `fa plan SPEC` adds some")
        return
    style = layout(console)
    progress = QueueProgress.from_dict(snapshot["progress"])
    if style == "plain":
        print_plain(console, [progress_line(progress)])
    else:
        console.print(progress_renderable(progress, width=20 if style == "compact" else 40))
    phase_rows = [[cell(phase), *(str(states[s]) for s in JOB_STATES)] for phase, states in snapshot["phases"].items()]
    phase_rows.append(["total", *(str(snapshot["totals"][s]) for s in JOB_STATES)])
    _print_table(console, style, "jobs by phase", ["phase", *JOB_STATES], phase_rows, left=1)
    if snapshot["running"]:
        wrap = {"heartbeat", "lease holder"}
        headers, rows = _running_rows(snapshot["running"], compact=style == "compact", full=style == "plain")
        if style == "wide" and _table_width(headers, rows, wrap) > console.width:
            style = "compact"  # a wide table that would not fit: the compact one, never a cut column
            headers, rows = _running_rows(snapshot["running"], compact=True)
        _print_table(console, style, "running", headers, rows, left=2, wrap=wrap)
    if snapshot["failed"]:
        label = (lambda condition: condition) if style == "plain" else compact_condition
        rows = [[str(r["id"]), cell(label(r["condition"])), str(r["seed"]), str(r["attempts"]), cell(r["error"])]
                for r in snapshot["failed"]]
        _print_table(console, style, "failed (fa retry --failed queues them again)",
                     ["job", "run", "seed", "attempts", "error"], rows, left=5, wrap={"error"})


def _print_table(console: Console, style: str, title: str, headers: list[str], rows: list[list[str]], *,
                 left: int, wrap: frozenset[str] | set[str] = frozenset()) -> None:
    """One table: plain text, or rich with every column fixed (never cut) but those in ``wrap``.

    :param left: the first ``left`` columns are left-justified, the rest right-justified
    """
    if style == "plain":
        console.print(Text(f"{title}:"), highlight=False, soft_wrap=True)
        print_plain(console, plain_lines(headers, rows))
        return
    table = Table(title=title, box=box.SIMPLE_HEAD if style == "compact" else box.HEAVY_HEAD)
    for index, header in enumerate(headers):
        justify = "left" if index < left or header in wrap else "right"
        if header in wrap:
            table.add_column(header, justify=justify, overflow="fold", ratio=1, min_width=len(header))
        else:
            _fixed_column(table, header, [r[index] for r in rows], justify)
    for row in rows:
        table.add_row(*(Text(cell) for cell in row), style="bold" if row[0] == "total" else None)
    console.print(table)


def _table_width(headers: list[str], rows: list[list[str]], wrap: frozenset[str] | set[str]) -> int:
    """The columns a heavy-box table of these cells needs, folding columns at their header's width."""
    widths = [len(h) if h in wrap else max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]
    return sum(widths) + 3 * len(widths) + 1


def _running_rows(running: list[dict[str, Any]], *, compact: bool, full: bool = False) -> tuple[list[str], list[list[str]]]:
    """The running table: job, run (its compact label), seed, progress, steps/s, last eval, then (wide) attempt and
    lease holder, and heartbeat; ``full``: the whole condition (plain text)."""
    slurm = any(r.get("slurm") for r in running) and not compact
    headers = ["job", "run", "seed", "progress", "steps/s", "eval" if compact else "last eval",
               *(() if compact else ("attempt", "lease holder")), "heartbeat", *(("slurm job_task @ node",) if slurm else ())]
    rows = []
    for r in running:
        beat = f"{r['heartbeat_age_s']:.0f}s ago" if r["heartbeat_age_s"] is not None else "-"
        if r["lease_expired"]:
            beat += " (lease expired: worker lost)"
        elif r.get("holder_dead"):
            beat += f" (presumed dead: {r['holder_dead']}; the next claim resumes it)"
        if r["cancel_requested"]:
            beat += " (cancelling)"
        done = 100 * r["steps"] / r["budget"]
        progress = (f"{done:.0f}% of {steps_text(r['budget'])}" if compact
                    else f"{r['steps']:,}/{r['budget']:,} ({done:.0f}%)")
        rows.append([
            str(r["id"]), cell(r["condition"] if full else compact_condition(r["condition"])),
            str(r["seed"]), progress, f"{r['steps_per_second']:,.0f}" if r["steps_per_second"] else "-",
            f"{r['last_eval_return']:.1f}" if r["last_eval_return"] is not None else "-",
            *(() if compact else (f"{r['attempts']}/{r['max_attempts']}", cell(r["lease_owner"] or "-"))),
            cell(beat), *((cell(_slurm_cell(r.get("slurm"))),) if slurm else ()),
        ])
    return headers, rows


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


# --- fa report ------------------------------------------------------------------------------


def print_report(result: ReportResult, console: Console) -> None:
    """The report's terminal summary and claims: compact below 100 columns, plain text when piped."""
    # Already imported by the report that made ``result``; at the top it would cost every command scipy.
    from fa_cli.report.tables import claim_cells, claims_lines, condition_cells

    style = layout(console)
    cells = condition_cells(result)
    for entry in cells:
        c = entry["condition"]
        label = (compact_label(c.env_id, c.arch, c.frame_stack, c.noise_label, c.variant or "") if style != "plain"
                 else c.label)
        entry["label"] = plain(label, one_line=True) + (f" @{entry['budget']:,}" if entry["budget"] else "")
    if style == "plain":
        headers = ["condition", "seeds", "final mean ± std", "mean [95% CI]", "AUC", "P(>mlp)", "behaviour", "flags"]
        rows = [[c["label"], c["seeds"], c["final"], c["ci"], c["auc"], f"{c['p']} {c['p_ci']}".strip(), c["behaviour"],
                 c["flags"]] for c in cells]
        print_plain(console, [f"fa report: {result.db}", *plain_lines(headers, rows)])
    else:
        table, behaviour = _summary_table(result, cells, compact=style == "compact", width=console.width)
        console.print(table)
        for c in cells:
            if c["flags"]:
                console.print(Text(f"{c['label']}: {c['flags']}", style="yellow"), highlight=False)
        left_out = ("" if behaviour else "behaviour, ") + ("AUC and P(>mlp)'s intervals" if style == "compact" else "")
        if left_out:
            console.print(Text(f"{left_out.removesuffix(', ')}: {result.out_dir}/summary.md"), highlight=False)
    if result.skipped:
        console.print(Text("not drawn: " + "; ".join(f"{k} ({v})" for k, v in result.skipped.items())),
                      soft_wrap=style == "plain")
    if result.claims:
        _print_claims(console, style, claim_cells(result), claims_lines(result))


# The wide layout shows the behaviour column only where it gets this many columns.
BEHAVIOUR_MIN_WIDTH = 40


def _summary_table(result: ReportResult, cells: list[dict[str, Any]], *, compact: bool, width: int) -> tuple[Table, bool]:
    """The conditions as a rich table, numbers never wrapped; and whether it has the behaviour column
    (wide layout, where :data:`BEHAVIOUR_MIN_WIDTH` columns are left for it; it folds, nothing else does)."""
    table = Table(title=f"fa report: {shown(result.db)}", caption=f"written to {result.out_dir}/ (index.md)",
                  box=box.SIMPLE_HEAD if compact else box.HEAVY_HEAD)
    columns = ([("condition", "label", "left"), ("seeds", "done", "left"), ("final ± std", "final", "right"),
                ("95% CI", "ci", "right"), ("P(>mlp)", "p", "right")] if compact else
               [("Condition", "label", "left"), ("Seeds", "seeds", "left"), ("Final mean ± std", "final", "right"),
                ("Mean [95% CI]", "ci", "right"), ("AUC", "auc", "right"), ("P(>mlp) [95% CI]", "p_both", "right")])
    for c in cells:
        c["p_both"] = f"{c['p']} {c['p_ci']}".strip()
    used = 1
    for header, key, justify in columns:
        values = [c[key] for c in cells]
        _fixed_column(table, header, values, justify)
        used += max([len(header), *map(len, values)]) + 3
    behaviour = not compact and width - used - 3 >= BEHAVIOUR_MIN_WIDTH
    if behaviour:
        table.add_column("Behaviour", overflow="fold", ratio=1)
    for c in cells:
        row = [Text(c[key]) for _, key, _ in columns]  # Text, not markup: "[n/a]" must print as written
        table.add_row(*row, *((Text(c["behaviour"]),) if behaviour else ()),
                      style="yellow" if c["partial"] else ("dim" if not c["has_data"] else None))
    return table, behaviour


def _print_claims(console: Console, style: str, cells: list[dict[str, Any]], lines: list[str]) -> None:
    """The testable claims: a table where it fits, else two lines a claim (the id never cut)."""
    title = "claims, primary endpoint (rule: claims.md)"
    headers = ["claim", "effect [95% CI]", "P(a>b) [95% CI]", "raw", "Holm", "seeds needed"]
    rows = [[plain(c["id"], one_line=True), c["effect"], c["p"], c["verdict"] + (" (endpoint-sensitive)" if c["sensitive"] else ""), c["holm"],
             c["needed"]] for c in cells]
    if style == "plain":
        print_plain(console, [f"{title}:", *plain_lines(headers, rows), *lines])
        return
    needed = sum(max([len(h), *(len(r[i]) for r in rows)]) + 3 for i, h in enumerate(headers)) + 1
    if style == "wide" and needed <= console.width:
        table = Table(title=title, box=box.HEAVY_HEAD)
        for index, header in enumerate(headers):
            _fixed_column(table, header, [r[index] for r in rows], "left")
        for row, c in zip(rows, cells):
            table.add_row(*(Text(x) for x in row[:3]), Text(row[3], style=VERDICT_STYLES[c["verdict"]]),
                          Text(row[4], style=VERDICT_STYLES[c["holm"]]), Text(row[5]))
        console.print(table)
    else:
        console.print(Text(title, style="bold"))
        for row, c in zip(rows, cells):
            console.print(Text(row[0], style="bold"), highlight=False, soft_wrap=True)
            console.print(Text("  effect " + row[1] + (f", P(a>b) {row[2]}" if row[2] else "")), highlight=False)
            detail = Text("  ")
            detail.append(row[3], style=VERDICT_STYLES[c["verdict"]])
            detail.append(", Holm ")
            detail.append(row[4], style=VERDICT_STYLES[c["holm"]])
            if row[5]:
                detail.append(f"; {row[5]} seeds needed")
            console.print(detail, highlight=False)
    for line in lines:
        console.print(Text(line))


# --- progress of the long commands ------------------------------------------------------------


class StageProgress:
    """A long call's progress (:mod:`fa_cli.stages`) on stderr: rich's progress on a terminal, one
    line per stage otherwise (a log gets each stage once, with its count when it ends).

    The lines wait until the command has run :data:`QUIET_SECONDS`: a command that fails at once
    (bad input found by the library) still says one line, its error, and nothing else.
    Use as a context manager and pass the object as the call's ``progress``.
    """

    QUIET_SECONDS = 2.0

    def __init__(self, console: Console, command: str):
        self.console, self.command = console, command
        self.interactive = console.is_terminal
        self._progress: Any = None
        self._task: Any = None
        self._stage: str | None = None
        self._last: tuple[int | None, int | None] = (None, None)
        self._held: list[Text] | None = []  # lines waiting for QUIET_SECONDS; None once they print at once
        self._lock = threading.Lock()
        self._timer = threading.Timer(self.QUIET_SECONDS, self._release)
        self._timer.daemon = True

    def __enter__(self) -> StageProgress:
        if self.interactive:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), console=self.console, transient=True)
            self._progress.__enter__()
        else:
            self._timer.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._timer.cancel()
        if self._progress is not None:
            self._progress.__exit__(*exc)
            return
        if exc[0] is not None:
            with self._lock:
                self._held = None if self._held is None else []  # failed at once: only its error
            return
        if self._stage is not None:
            self._line_end()
        self._release()

    def __call__(self, stage: str, done: int | None = None, total: int | None = None) -> None:
        if stage.startswith("notice: "):
            self._say(Text("notice: ", style="yellow") + Text(stage.removeprefix("notice: ")))
            return
        if self._progress is not None:
            description = f"{self.command}: {stage}"
            if self._task is None:
                self._task = self._progress.add_task(description, total=total)
            self._progress.update(self._task, description=description, total=total, completed=done or 0)
            return
        if stage != self._stage:
            if self._stage is not None:
                self._line_end()
            self._stage = stage
            self._say(Text(f"{time.strftime('%H:%M:%S')} {self.command}: {stage}"))
        self._last = (done, total)

    def _line_end(self) -> None:
        """A counted stage's count when it ends (one line, not one per item)."""
        done, total = self._last
        if done is not None and total:
            self._say(Text(f"{time.strftime('%H:%M:%S')} {self.command}: {self._stage}: {done:,} of {total:,}"))
        self._last = (None, None)

    def _say(self, line: Text) -> None:
        with self._lock:
            if self._held is not None:
                self._held.append(line)
                return
        self.console.print(line, highlight=False, soft_wrap=True)

    def _release(self) -> None:
        """Print the lines held so far, and every later one at once."""
        with self._lock:
            held, self._held = self._held or [], None
            for line in held:
                self.console.print(line, highlight=False, soft_wrap=True)
