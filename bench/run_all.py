"""Run every benchmark and write BENCHMARKS.md.

    .venv/bin/python bench/run_all.py            # the full run (about 30 minutes on a quiet 2-core machine)
    .venv/bin/python bench/run_all.py --quick    # a few minutes: same figures, smaller budgets
    .venv/bin/python bench/run_all.py --only floor overhead   # some of them: only their sections are rewritten

Each benchmark runs in its own process and leaves its JSON in ``bench/results/``
(``--out``); BENCHMARKS.md is written from those files, so a partial run keeps
the sections it did not re-run: only the sections of the benches that ran (and
their Targets rows) are rewritten. What the file holds that no benchmark writes
(sections, subsections and Targets rows measured by one bench on its own and
written by hand) is carried over (``keep_written_by_hand``; ``--drop-hand-written``
writes the file from the JSON results alone). Every figure is a median over rounds, and
every comparison a ratio of two things measured side by side, so load from other
processes on a shared machine hits both alike; the machine, its load average and
its busiest other processes are recorded at the start of the run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PYTHON, REPO, log  # noqa: E402

BENCHES = ("floor", "overhead", "workers", "queue", "checkpoint", "arch", "minibatch", "grouped", "fixes")


def run_bench(name: str, quick: bool, out_dir: Path, extra: list[str] | None = None) -> dict[str, Any] | None:
    path = out_dir / f"{name}.json"
    args = [PYTHON, str(REPO / "bench" / f"bench_{name}.py"), "--json", str(path), *(["--quick"] if quick else []), *(extra or [])]
    log(f"== {name}: {' '.join(args[1:])}")
    started = time.perf_counter()
    result = subprocess.run(args, cwd=REPO, stdout=subprocess.PIPE, text=True)
    log(f"== {name}: exit {result.returncode} after {time.perf_counter() - started:.0f} s")
    if result.returncode != 0:
        return None
    return json.loads(path.read_text())


def load(out_dir: Path, name: str) -> dict[str, Any] | None:
    path = out_dir / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def training_rates(overhead: dict[str, Any] | None) -> dict[str, Any] | None:
    """fa's measured training steps/s (mlp, excl. eval) per env, for the checkpoint shares."""
    if not overhead:
        return None
    rates: dict[str, Any] = {env: s["fa"]["train_steps_per_s"] for env, s in overhead["envs"].items()}
    budget = ", ".join(f"{env} {s['steps']:,} steps" for env, s in overhead["envs"].items())
    rates["_source"] = f"bench_overhead.py in this run (fa training steps/s of mlp, {budget}{', quick' if overhead.get('quick') else ''})"
    return rates


def loads(value: Any) -> list[float]:
    if isinstance(value, dict):
        return [x for k, v in value.items() for x in (v if k in ("load_1m", "load_1m_start_end") and isinstance(v, list) else
                                                      [v] if k == "load_1m" else loads(v))]
    if isinstance(value, list):
        return [x for v in value for x in loads(v)]
    return []


def verdict(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


def write_markdown(out_dir: Path, benches: tuple[str, ...] = BENCHES) -> str:
    """BENCHMARKS.md from the JSON results in ``out_dir``: the machine, the Targets rows and the
    sections of ``benches`` (all by default), the other benches' left out."""
    import bench_arch
    import bench_checkpoint
    import bench_fixes
    import bench_floor
    import bench_grouped
    import bench_minibatch
    import bench_overhead
    import bench_queue
    import bench_workers

    meta = load(out_dir, "machine") or {}
    m = meta.get("machine", {})
    command = meta.get("command", ".venv/bin/python bench/run_all.py")
    every = {name: load(out_dir, name) for name in BENCHES}
    r = {name: every[name] if name in benches else None for name in BENCHES}
    seen_loads = [x for name in BENCHES if every[name] for x in loads(every[name])]  # the full run's, as The machine is
    quietness = ""
    if seen_loads:
        quietness = (f"During this run the 1-minute load average (the benchmarks' own processes included) stayed between "
                     f"{min(seen_loads):.2f} and {max(seen_loads):.2f} on {m.get('cores', 2)} cores"
                     f"{' (nearly quiet: little else was running)' if max(seen_loads) < 1.6 else ''}. ")

    def how(name: str) -> str:
        res = r[name]
        mode = " --quick" if res and res.get("quick") else ""
        took = f"; took {res['seconds']:.0f} s" if res and "seconds" in res else ""
        seen = loads(res)
        load = f"; 1-minute load average during it: {min(seen):.2f} to {max(seen):.2f}" if seen else ""
        command = res.get("command") if res else None
        if command:  # the bench's own command line, where it records one
            return f"Reproduce: `{command}`{took}{load}."
        return f"Reproduce: `.venv/bin/python bench/bench_{name}.py{mode}` (or `bench/run_all.py{mode} --only {name}`){took}{load}."

    lines = [
        "# Benchmarks",
        "",
        f"Written by `{command}`. Every figure is a median over several rounds; every "
        "comparison is a ratio of two things measured side by side in the same rounds (interleaved, the order "
        "rotating), so that load from other processes hits both alike. Where the tables give CPU-time figures "
        "too, those are this process's CPU seconds: less sensitive to waiting for a core than wall time. A "
        "section that one bench measured on its own names the command and the machine that gave it. Each "
        "section holds its current table; the JSON of every run, with its date, is in `bench/results/`.",
        "",
        "## The machine",
        "",
        f"- CPU: {m.get('cpu', '?')}, {m.get('cores', '?')} cores; memory {m.get('memory_gib', '?')} GiB; Linux {m.get('kernel', '?')}",
        f"- Python {m.get('python', '?')}, torch {m.get('torch', '?')} (CPU, one thread per training process), "
        f"Stable-Baselines3 {m.get('sb3', '?')}, gymnasium {m.get('gymnasium', '?')}, SQLAlchemy {m.get('sqlalchemy', '?')}, "
        f"PostgreSQL {m.get('postgresql') or 'not reachable'} (local server, default settings)",
        f"- fa at commit {m.get('commit', '?')}{' (with uncommitted changes)' if meta.get('dirty') else ''}",
        f"- Mode: {'**quick** (smaller budgets; same figures)' if meta.get('quick') else 'full'}",
        f"- **The machine is shared**: other agents work on it (tests, training runs, profiling) and their load comes and "
        f"goes, which is why every figure is a side-by-side ratio. {quietness}"
        f"Load average at the start: {', '.join(str(x) for x in m.get('load_average', []))} (1, 5, 15 min); "
        f"at the end: {', '.join(str(x) for x in meta.get('load_average_end', []))}. Busiest other processes at the start "
        f"(CPU share over 2 s):",
    ]
    lines += [f"  - `{p}`" for p in meta.get("busy", [])] or ["  - (none above 5% CPU)"]
    for rerun in meta.get("reruns", []):
        lines.append(f"- Re-run later with `{rerun['command']}` (load average at its start: "
                     f"{', '.join(str(x) for x in rerun['load_average'])}); those sections are from that run.")
    lines += ["", "## Targets", ""]
    targets = []
    if r["overhead"]:
        for env, s in r["overhead"]["envs"].items():
            targets.append(f"| fa job training steps/s vs plain SB3, {env} | >= 0.95x | {s['ratio_train']:.3f}x (CPU time: "
                           f"{s['ratio_train_cpu']:.3f}x) | {verdict(s['ratio_train'] >= 0.95)} |")
    if r["workers"]:
        w = r["workers"]
        targets.append(f"| 2 workers vs 1, total steps/s | >= 1.85x | {w['speedup_command']:.2f}x (command), {w['speedup_jobs']:.2f}x "
                       f"(jobs); the machine gave 2 processes {w['speedup_control']:.2f}x | {verdict(w['speedup_command'] >= 1.85)} |")
    if r["queue"]:
        q = r["queue"]
        targets.append(f"| planning 10,000 jobs (SQLite) | < 2 s | {q['plan']['sqlite']['median']:.2f} s | "
                       f"{verdict(q['plan']['sqlite']['median'] < 2)} |")
        targets.append(f"| `fa report` on 200 finished jobs | < 10 s | {q['views']['fa report']['median']:.2f} s | "
                       f"{verdict(q['views']['fa report']['median'] < 10)} |")
    if r.get("arch"):
        a = r["arch"]
        targets.append(f"| Frame Attention time per PPO step vs mlp (LunarLander, 20 noisy dims, F=4) | <= {a.get('target', 1.3)}x | "
                       f"{a['frame_attention_vs_mlp']:.2f}x (section 6) | {verdict(a['target_met'])} |")
        worst, variants_ok = bench_arch.variants_met(a)
        if variants_ok is not None:
            targets.append(f"| each variant's time per PPO step vs mlp (same setting) | <= {bench_arch.VARIANT_TARGET}x | "
                           f"{worst:.2f}x, the slowest (section 6) | {verdict(variants_ok)} |")
    if r.get("grouped"):
        targets += bench_grouped.target_rows(r["grouped"], verdict)
    if targets:
        lines += ["| target | wanted | measured | |", "|---|---|---|---|", *targets]
    else:
        lines.append("(no results yet)")
    sections = [
        ("floor", "1. The floor: env steps/s on one core", bench_floor),
        ("overhead", "2. Orchestrator overhead: plain SB3 script vs an fa job", bench_overhead),
        ("workers", "3. Workers: 2 against 1 on this 2-core machine", bench_workers),
        ("queue", "4. Queue: planning, claims, status and report", bench_queue),
        ("checkpoint", "5. Checkpoint cost", bench_checkpoint),
        ("arch", "6. Architectures: Frame Attention and the variants against mlp", bench_arch),
        ("minibatch", "6b. One PPO minibatch: forward, backward, optimizer, against the floor", bench_minibatch),
        ("grouped", "9. The grouped engine: K seeds in one process against the SB3 path", bench_grouped),
        ("fixes", "Before and after the performance fix", bench_fixes),
    ]
    notes = notes_for(r)
    for name, title, module in sections:
        if name not in benches:
            continue
        lines += ["", f"## {title}", ""]
        lines += [common.describe(module), ""]
        if r[name] is None:
            lines.append("(not run, or it failed: see the run's log)")
            continue
        lines.append(module.markdown(r[name]))
        lines += ["", how(name)]
        if notes.get(name):
            lines += ["", *notes[name]]
        grouped_ant = load(out_dir, "grouped_ant") if name == "grouped" else None
        if grouped_ant:  # written by bench_grouped.py --env AntBulletEnv-v0 --json bench/results/grouped_ant.json
            lines += ["", "### 9a. The same on AntBulletEnv-v0", "", bench_grouped.markdown(grouped_ant), "",
                      f"Reproduce: `.venv/bin/python bench/bench_grouped.py --env AntBulletEnv-v0 --ks {' '.join(grouped_ant.get('ks', ['3']))} "
                      f"--rounds {grouped_ant['rounds']} --steps {grouped_ant['steps_per_round']} --json bench/results/grouped_ant.json`; "
                      f"took {grouped_ant['seconds']:.0f} s{bench_grouped.load_note(grouped_ant)}."]
        ant = load(out_dir, "arch_ant") if name == "arch" else None
        if ant:  # written by bench_arch.py --env AntBulletEnv-v0 --json bench/results/arch_ant.json (not run by run_all)
            lines += ["", "### 6a. The same on AntBulletEnv-v0", "", bench_arch.markdown(ant), "",
                      f"Reproduce: `.venv/bin/python bench/bench_arch.py --env AntBulletEnv-v0 --rounds {ant['rounds']} "
                      f"--steps {ant['steps_per_round']} --json bench/results/arch_ant.json`; took {ant['seconds']:.0f} s."]
    lines += ["", "## Elsewhere", "",
              "- The grouped engine against the SB3 path over a whole budget (the returns, not the speed):\n"
              "  `bench/bench_engine_proof.py` (about 5 CPU-hours at its defaults).",
              "- `fa report` alone, with its own options: `bench/bench_report.py` (its database builder is reused by "
              "section 4).", ""]
    return "\n".join(lines)


def notes_for(r: dict[str, Any]) -> dict[str, list[str]]:
    """Short readings of the figures, written from the numbers themselves."""
    notes: dict[str, list[str]] = {}
    if r["floor"]:
        envs = r["floor"]["envs"]
        ll, ant = envs.get("LunarLanderContinuous-v3"), envs.get("AntBulletEnv-v0")
        if ll and ant:
            notes["floor"] = [
                f"Reading: per step, fa's env wrappers (behaviour probe + Monitor) cost "
                f"{(1 / ll['make_env_vs_raw'] - 1) * 100:+.0f}% on LunarLander (its probe sums engine power every step) and "
                f"{(1 / ant['make_env_vs_raw'] - 1) * 100:+.0f}% on Ant (its probe reads the torso only at episode ends). "
                f"The simulator dominates Ant ({1e6 / ant['raw']['median_steps_per_cpu_s']:.0f} µs a step): PPO's training "
                f"speed there is bounded by pybullet, not by anything in fa or SB3."
            ]
    if r["overhead"]:
        rows = r["overhead"]["envs"]
        stock = "; ".join(f"{env} {s['ratio_vs_default']:.2f}x" for env, s in rows.items())
        notes["overhead"] = [
            "Reading: the fa job does everything the plain script does plus, per env step, one more wrapper call "
            "(the behaviour probe) and, per vectorized step, the job's callbacks (episode bookkeeping, a clock check; a "
            "heartbeat every 10 s); per eval point, a checkpoint and one transaction (milliseconds, table above); once, "
            "the eval env and the claim. Profiled with cProfile on a LunarLander job (16,384 steps): `learn()` takes "
            "2-3% longer in the fa job than in the plain script (the wrapper and the callback), and the fixed costs are "
            "about 0.1 s, so the ratio improves with the budget. Against a stock SB3 script fa is faster "
            f"({stock}), because `policy_for` gives every arch torch's fused Adam (SB3's default runs Adam as a loop of "
            "ops per parameter tensor).",
        ]
        if not all(all(s["same_trajectory"]) for s in rows.values()):
            notes["overhead"] += ["", "Same learning trajectory: on LunarLander the fa job and the plain script end with "
                                  "bit-identical weights (same seeds, same config), so the ratio measures fa alone. On Ant "
                                  "they do not: `fa_cli.envs.make_env` resets a pybullet env once when it creates it (to "
                                  "swallow pybullet's connect message), and the seeded reset that follows then starts "
                                  "~1e-4 away from a fresh env's first state; the trajectories diverge from there, with "
                                  "the same work per step in expectation (Ant's step cost is the physics)."]
    if r["workers"]:
        w = r["workers"]
        k = w["workers_2"].get("cores_used"), w["workers_1"].get("cores_used")
        met = w["speedup_command"] >= 1.85
        text = (f"Reading: two workers gave {w['speedup_command']:.2f}x the throughput of one "
                f"({'target met' if met else 'target missed'}); in the same rounds the machine gave two CPU-bound "
                f"Python processes {w['speedup_control']:.2f}x of one. ")
        if k[0] and k[1]:
            text += (f"The speed-up is the CPU the workers got times how well they used it: `fa work --workers 2` got "
                     f"{k[0]:.2f} cores' worth of CPU time against {k[1]:.2f} for one worker ({k[0] / k[1]:.2f}x), and "
                     f"trained {w['efficiency_cpu']:.2f}x as many steps per CPU second as one worker. So the workers "
                     f"themselves scale (they share nothing but the database: a write per heartbeat or checkpoint, "
                     f"seconds apart); what bounds the speed-up is the cores the machine can give them. ")
        text += ("On a machine shared with other work that depends on the others' load. The command's figure also pays the "
                 "workers' start-up (spawned processes importing torch and SB3, 2-4 s), in parallel for two workers.")
        notes["workers"] = [text]
    if r["checkpoint"]:
        worst = max(r["checkpoint"]["rows"], key=lambda row: max(v["share"] for k, v in row.items() if isinstance(v, dict)))
        share = max(v["share"] for k, v in worst.items() if isinstance(v, dict))
        notes["checkpoint"] = [
            f"Reading: the most expensive cell is {worst['env']} {worst['arch']} at {share * 100:.2f}% of the time between "
            "checkpoints: checkpointing is not worth optimizing. PostgreSQL's record_progress is slower than SQLite's: the "
            "blob goes over a socket as bytea, and the commit waits for the WAL flush."
        ]
    if r["arch"]:
        a = r["arch"]
        ratio, met = a.get("frame_attention_vs_mlp"), a.get("target_met")
        sizes = a.get("frame_attention_kwargs") or {}
        at = f"d_model {sizes.get('d_model', '?')}, heads {sizes.get('heads', '?')}"
        rows = {row["arch"]: row for row in a["rows"]}
        split = ""
        if "mlp" in rows and "frame_attention" in rows:
            mlp, fa = rows["mlp"], rows["frame_attention"]
            extra_update = fa["median_update_s"] - mlp["median_update_s"]
            extra_rollout = fa["median_rollout_s"] - mlp["median_rollout_s"]
            split = (f" Of the extra wall time per round, {extra_update:.1f} s is in the update (PPO's epochs over "
                     f"minibatches of 64) and {extra_rollout:.1f} s in the rollout.")
        base_ratio = rows.get("frame_attention (baseline)", {}).get("time_per_step_vs_mlp")
        before = (f" The same extractor as it was before the hand-written backward (the `(baseline)` rows, trained in the same rounds) took "
                  f"{base_ratio:.2f}x." if base_ratio else "")
        if ratio is not None:
            notes["arch"] = [
                f"Reading: the target is {'met' if met else '**not met**'}: Frame Attention takes {ratio:.2f}x the CPU "
                f"time per step of `mlp` at {at}{' (the defaults)' if not a.get('arch_kwargs') else ''}, against "
                f"{a.get('target', 1.3)}x wanted.{before}{split} Section 6b splits one minibatch into forward, backward "
                "and optimizer against the arithmetic floor. What bounds it: the extractor's arithmetic is small (the "
                "1792->64 first layer of g is most of it), but on one CPU thread its tensors of B*d*d*heads attention "
                "weights and B*d*d_model tokens, and g's 115k weights with their gradients and Adam moments, do not fit "
                "the core's cache between the phases of a minibatch, and every op costs its launch: the extractor runs "
                "at several times its floor. torch.compile (inductor, torch 2.13) was tried again: 75 s to compile the "
                "extractor, and forward+backward 1.3x slower than eager, so it is not used. Shrinking the model is not "
                "the answer (the paper gives no sizes; the defaults stay).",
            ]
    if r.get("minibatch"):
        notes["minibatch"] = [  # the 2026-12-15 measurements (figures quoted from those runs)
            "Reading: per minibatch of 64, Frame Attention's extractor costs several times its arithmetic floor. The floor column counts the folded evaluation's multiply-adds (the 1792->64 first layer of g is 7.3 M of the 8.3 M; forward, and twice that backward) at the measured product rate, plus six elementwise passes over the 200,704 attention weights (softmax forward and backward): about 0.7 ms, against 3.4-4.7 ms that Frame Attention adds to `mlp`'s minibatch in these runs. What was measured, side by side (this bench and bench_arch.py with `--baseline`, at the loads noted):",
            "",
            "- **a custom autograd Function with a hand-written backward** (kept: `_FrameAttentionFunction`): it saves only the tensors the forward made anyway, carries the folded projections into the backward, lays every batched product over the weights out with the F side as rows (2-3x faster per product in isolation), accumulates the gradients into H~ in place in the observations' layout, and no longer materialises a zero gradient for the weights output (146 µs a step in a profile). Per minibatch it measured the same as autograd through the old forward: 5.01 vs 5.03 ms (load ~3) and 7.02 vs 6.90 ms (load ~5, the table above). In context the products and the softmax are bound by moving their 800 kB tensors through a cache that g's weights, gradients and Adam moments (2 MB) also need, not by launching ops;\n- **the softmax and the value product in one pass** (not kept): the backward can avoid the scores' gradient altogether (dS = A (H~ dT - c) has rank F, so dS^T H~ = dT . M - c T with M the attention-weighted second moments of H~, formed in the forward's product, and the gradient into H~ is one product of A with a 24-row matrix): 12% slower per minibatch (6.59 vs 5.90 ms, load ~5), its 24-row operand being about as large as what it replaced;\n- **persistent scratch buffers** for the backward's weight-sized temporaries (not kept): no change (4.33 vs 4.30 ms);\n- **the rollout path** (kept): without autograd the folded weights are reused between calls while the weights do not change, and the softmax is torch's own with subnormals flushed (one op instead of the floored six): the rollout call (16 observations) 5-10% faster (1.48 vs 1.65 ms above; 1.08 vs 1.14 ms at load ~3);\n- **the variants**: scores formed transposed, with the flushed softmax as its own autograd node, measured 8% slower per minibatch (7.79 vs 7.20 ms) and was not kept; they keep their forward, with the inference reuse of their folds; they measure as before;\n- **torch.compile** (inductor, torch 2.13) of the extractor: 75 s to compile, forward+backward 1.3x slower than eager (3.3 vs 4.3 ms): still slower, not used.",
            "",
            "Noticed and left alone: each Frame Attention minibatch takes about 37 minor page faults (mlp's: none), from glibc returning freed large blocks to the system; with `MALLOC_MMAP_THRESHOLD_` and `MALLOC_TRIM_THRESHOLD_` raised it took about 1. That would be a process-wide allocator setting for the worker (fa_cli/worker.py or train.py, not the extractor's to make), and its effect on time was not measured side by side here.",
        ]
    if r["fixes"]:
        without_fix = ""
        train = r["fixes"]["measures"].get("train")
        lunar = (r["overhead"] or {}).get("envs", {}).get("LunarLanderContinuous-v3")
        if train and lunar:
            without_fix = (f" In the table above the fix is worth {train['speedup_cpu']:.3f}x of the job's training speed "
                           f"(CPU time), so without it section 2's LunarLander ratio ({lunar['ratio_train']:.3f}x) would be "
                           f"about {lunar['ratio_train'] / train['speedup_cpu']:.2f}x.")
        notes["fixes"] = [
            "What was slow, and what changed (commit message has the details):",
            "",
            "- **Planning** (target < 2 s; 6.1 s before, on this machine at load ~3.5). cProfile of `add_jobs` for the "
            "10,000-job spec: 60,000 calls of `dataclasses.asdict` (five `JobConfig.key` per job, each an asdict of the "
            "whole config with its nested PPO kwargs, plus one `to_dict`) were 85% of the time. Now `add_jobs` takes each "
            "key once, caches noisy positions per (env, noise, seed), and `JobConfig.canonical_json` serializes a shallow "
            "dict (json.dumps only reads it) while `to_dict` deep-copies one: a key costs 23 µs instead of 73. Keys, "
            "canonical JSON and dicts are unchanged (checked on all 10,304 configs of the specs in jobs/ and this bench).",
            "- **LunarLander's behaviour probe** (`envs._lander_engine_power`, run on every training step): four NumPy "
            "calls on two scalars, ~16 µs a step (cProfile of an fa job: 0.64 s of 16.5 s, 3.9%), the largest "
            "fa-specific cost per step: before the fix the LunarLander job measured 0.93-0.95x the plain script "
            "(quick runs under load, CPU time). Now plain float arithmetic, 1.3 µs, identical results (checked on "
            "200,000 random actions including NaN, inf and the clip boundaries)." + without_fix,
        ]
    return notes


# The bullets of "The machine" that write_markdown writes; any other bullet there was written by hand.
GENERATED_BULLETS = ("- CPU:", "- Python ", "- fa at commit", "- Mode:", "- **The machine is shared**", "- Re-run later with")


def _blocks(lines: list[str], marker: str) -> list[tuple[str, list[str]]]:
    """``(heading, lines)`` at each line starting with ``marker`` ("## " or "### "); the first
    block, heading "", holds what comes before the first heading."""
    blocks: list[tuple[str, list[str]]] = [("", [])]
    for line in lines:
        if line.startswith(marker):
            blocks.append((line, []))
        blocks[-1][1].append(line)
    return blocks


def _items(lines: list[str], starts: tuple[str, ...]) -> list[list[str]]:
    """Lines grouped into items: each line starting with one of ``starts`` opens one, the lines
    that follow (a bullet's indented continuation) belong to it; lines before the first are dropped."""
    items: list[list[str]] = []
    for line in lines:
        if line.startswith(starts):
            items.append([line])
        elif items and line.strip():
            items[-1].append(line)
    return items


def _first_cell(row: str) -> str:
    return row.split("|")[1].strip() if row.count("|") >= 2 else row


def keep_written_by_hand(old: str, new: str) -> str:
    """``new`` (what this run writes: :func:`write_markdown` of the benches it ran) in ``old``, the file as it was.

    Sections' tables and readings are often measured by one bench on its own and written by
    hand (a before/after run with ``--baseline``, on another VM): rewriting the file from the
    JSON results alone would drop them, and a partial run would put back the text of results
    older than them. Kept from ``old``: its ``##`` sections that ``new`` lacks, in their place
    (each after the section it followed); the ``###`` subsections of the sections both have
    that ``new``'s lack (after the new content); the Targets rows of the targets that no new
    row measures (the table keeps ``old``'s order, each new row in place of the old row of its
    target, the first cell); and the bullets of The machine that the run does not write (those
    say where the kept sections came from). ``new``'s text replaces the rest: its header, The
    machine's bullets of its own, its Targets rows, and its sections up to their first ``###``
    subsection.
    """
    old_sections = _blocks(old.splitlines(), "## ")[1:]
    merged = _blocks(new.splitlines(), "## ")
    titles = [title for title, _ in merged]
    cursor = 0
    for title, lines in old_sections:
        if title not in titles:
            cursor += 1
            merged.insert(cursor, (title, lines))
            titles.insert(cursor, title)
            continue
        cursor = titles.index(title)
        body = merged[cursor][1]
        if title == "## The machine":
            extra = [item for item in _items(lines, ("- ",)) if not item[0].startswith(GENERATED_BULLETS)]
            at = max(i for i, line in enumerate(body) if line.strip()) + 1
            body[at:at] = [line for item in extra for line in item]
        elif title == "## Targets":  # old's rows in their order, each replaced by the new row of its target
            fresh = {_first_cell(row): row for row in body if row.startswith("|")}
            rows = [i for i, line in enumerate(body) if line.startswith("|")]
            if not rows:  # no target among the benches that ran
                body[:] = lines
                continue
            table = [fresh.pop(_first_cell(row), row) for row in lines if row.startswith("|")]
            body[rows[0]:rows[-1] + 1] = table + list(fresh.values())
        new_subsections = {heading for heading, _ in _blocks(body, "### ")[1:]}
        for heading, sub in _blocks(lines, "### ")[1:]:
            if heading not in new_subsections:
                while body and not body[-1].strip():
                    body.pop()
                body += ["", *sub]
    text = "\n".join(line for _, lines in merged for line in lines)
    return text.rstrip("\n") + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller budgets (a few minutes)")
    parser.add_argument("--only", nargs="+", choices=BENCHES,
                        help="run only these (default: all); only their sections of BENCHMARKS.md are rewritten")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results", help="folder for the JSON results")
    parser.add_argument("--markdown", type=Path, default=REPO / "BENCHMARKS.md")
    parser.add_argument("--write-only", action="store_true",
                        help="rewrite BENCHMARKS.md from the JSON results (those of --only, else all); run nothing")
    parser.add_argument("--drop-hand-written", action="store_true",
                        help="write BENCHMARKS.md from the JSON results alone, without the sections and rows "
                             "written by hand that it would otherwise keep")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    command = ".venv/bin/python bench/run_all.py" + (" --quick" if args.quick else "") + (f" --only {' '.join(args.only)}" if args.only else "")
    if not args.write_only:
        started = time.perf_counter()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "fa_cli"], cwd=REPO, capture_output=True, text=True).stdout.strip())
        previous = load(args.out, "machine")
        rerun = {"command": command, "load_average": [round(x, 2) for x in common.load_average()]}
        meta = {"machine": common.machine(), "busy": common.busy_processes(), "quick": args.quick, "dirty": dirty,
                "command": command}
        log(f"machine: {meta['machine']}")
        for name in args.only or BENCHES:
            extra = None
            if name == "checkpoint":
                rates = training_rates(load(args.out, "overhead"))
                if rates:
                    rates_path = args.out / "rates.json"
                    rates_path.write_text(json.dumps(rates, indent=2) + "\n")
                    extra = ["--rates", str(rates_path)]
            if name == "grouped":
                extra = ["--compile", "--sbx"]  # SBX where it is installed; left out, and said so, where not
            run_bench(name, args.quick, args.out, extra)
        meta["load_average_end"] = [round(x, 2) for x in common.load_average()]
        meta["finished"] = time.strftime("%Y-%m-%d %H:%M %Z")
        meta["seconds"] = seconds = round(time.perf_counter() - started)
        if args.only and previous:  # a partial re-run: keep the full run's description, note this one
            rerun["finished"] = meta["finished"]
            meta = {**previous, "reruns": [*previous.get("reruns", []), rerun]}
        (args.out / "machine.json").write_text(json.dumps(meta, indent=2) + "\n")
        log(f"all done in {seconds} s")
    markdown = write_markdown(args.out, BENCHES if args.drop_hand_written else tuple(args.only or BENCHES))
    if args.markdown.exists() and not args.drop_hand_written:
        markdown = keep_written_by_hand(args.markdown.read_text(), markdown)
    args.markdown.write_text(markdown)
    log(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
