"""The grouped engine's exactness proofs, on real envs and real PPO updates (tiny budgets).

1. With K = 1, the weights after 3 updates equal SB3's own ``PPO.learn`` (same seed, same config,
   every arch), which holds only with the same minibatch order and the same action samples.
2. Seed s trained in a group of K = 4 ends where seed s trained alone ends.
"""

from __future__ import annotations

import pytest
import torch

from fa_cli.architectures import ARCHS
from fa_cli.training.agent import build_model
from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.envs import build_vec_env, env_seed
from fa_cli.training.grouped import GroupedPPO, GroupError, Seed, StackedPolicies

N_ENVS, N_STEPS = 2, 16
UPDATES = 3
BUDGET = UPDATES * N_ENVS * N_STEPS


def config(arch: str, seed: int = 0, *, env_id: str = "LunarLander-v3", attention_in: str = "actor", **ppo: object) -> JobConfig:
    return JobConfig(
        env_id=env_id, arch=arch, frame_stack=1 if arch == "mlp" else 2, noise=NoiseConfig("uniform", 2), seed=seed,
        n_envs=N_ENVS, normalize=True, attention_in=attention_in,
        ppo={"n_steps": N_STEPS, "batch_size": 8, "n_epochs": 2, **ppo},
    )


def model(cfg: JobConfig):
    """A fresh job model as fa's run_job builds it (seeded build, then the stack's own env seeds)."""
    env = build_vec_env(cfg, training=True)
    ppo = build_model(cfg, env)
    env.seed(env_seed(cfg.seed, 0, "train"))
    return ppo


def weights(ppo) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in ppo.policy.parameters()])


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def grouped(cfgs: list[JobConfig], budget: int = BUDGET) -> list:
    """Each config's model trained to ``budget`` in one group (each Seed takes its RNG states right after its build)."""
    seeds = []
    for cfg in cfgs:
        seeds.append(Seed(model(cfg)))
    GroupedPPO(seeds).learn([budget] * len(seeds))
    return [s.model for s in seeds]


GSDE = {"use_sde": True, "sde_sample_freq": 4}  # as Ant's preset explores
# The fast tier proves it for vanilla PPO (torch.func.vmap over the stack) and Frame Attention (a
# call per seed into the stack); the slow tier for every arch and variant.
SLOW = pytest.mark.slow
CASES = [pytest.param(arch, "LunarLander-v3", "actor", {}, id=arch, marks=() if arch in ("mlp", "frame_attention") else SLOW)
         for arch in ARCHS] + [
    pytest.param("frame_attention", "LunarLander-v3", "both", {}, id="frame_attention-both", marks=SLOW),
    pytest.param("mlp", "LunarLanderContinuous-v3", "actor", {}, id="mlp-continuous", marks=SLOW),
    pytest.param("mlp", "LunarLanderContinuous-v3", "actor", GSDE, id="mlp-continuous-gsde"),
    pytest.param("frame_attention", "LunarLanderContinuous-v3", "actor", GSDE, id="frame_attention-continuous-gsde", marks=SLOW),
]


@pytest.mark.parametrize(("arch", "env_id", "attention_in", "ppo"), CASES)
def test_one_seed_equals_sb3(arch: str, env_id: str, attention_in: str, ppo: dict) -> None:
    cfg = config(arch, 3, env_id=env_id, attention_in=attention_in, **ppo)
    reference = model(cfg)
    reference.learn(BUDGET, reset_num_timesteps=False, log_interval=None)
    (mine,) = grouped([cfg])
    assert mine.num_timesteps == reference.num_timesteps == BUDGET
    assert mine._n_updates == reference._n_updates
    assert relative(weights(mine), weights(reference)) < 1e-5
    # The Adam states, which a checkpoint stores, agree too.
    for p, q in zip(mine.policy.parameters(), reference.policy.parameters(), strict=True):
        a, b = mine.policy.optimizer.state[p], reference.policy.optimizer.state[q]
        assert float(a["step"]) == float(b["step"])
        assert relative(a["exp_avg_sq"].flatten(), b["exp_avg_sq"].flatten()) < 1e-4
    # What fa's diagnostics read from SB3's logger.
    for key in ("train/value_loss", "train/approx_kl", "train/n_updates", "train/clip_range", "train/explained_variance"):
        assert mine.logger.name_to_value[key] == pytest.approx(reference.logger.name_to_value[key], rel=1e-4, abs=1e-7)


@pytest.mark.parametrize("arch", ["mlp", pytest.param("frame_attention", marks=SLOW)])
def test_a_seed_in_a_group_of_four_equals_it_alone(arch: str) -> None:
    cfgs = [config(arch, seed) for seed in range(4)]
    together = grouped(cfgs)
    for s in (0, 2):
        (alone,) = grouped([cfgs[s]])
        assert relative(weights(together[s]), weights(alone)) < 1e-6
    assert relative(weights(together[0]), weights(together[1])) > 1e-2  # the seeds did differ


def test_seeds_at_different_steps_end_each_at_its_budget() -> None:
    """A group whose seeds stand at different steps (a resumed job) trains each to its own target,
    with its own learning-rate progress and Adam step counts, and each equals its solo run."""
    cfgs = [config("mlp", seed) for seed in (0, 1)]
    ahead = model(cfgs[0])
    ahead.learn(N_ENVS * N_STEPS, reset_num_timesteps=False, log_interval=None)  # one update by SB3 itself
    seeds = [Seed(ahead)]  # its RNG streams as that learn left them
    behind = model(cfgs[1])
    seeds.append(Seed(behind))
    GroupedPPO(seeds).learn([BUDGET, 2 * N_ENVS * N_STEPS])
    assert (ahead.num_timesteps, behind.num_timesteps) == (BUDGET, 2 * N_ENVS * N_STEPS)
    alone = model(cfgs[0])
    alone.learn(BUDGET, reset_num_timesteps=False, log_interval=None)
    assert relative(weights(ahead), weights(alone)) < 1e-5
    (behind_alone,) = grouped([cfgs[1]], 2 * N_ENVS * N_STEPS)
    assert relative(weights(behind), weights(behind_alone)) < 1e-6


def test_models_of_different_conditions_are_refused() -> None:
    with pytest.raises(GroupError, match="n_steps"):
        GroupedPPO([Seed(model(config("mlp"))), Seed(model(config("mlp", 1, n_steps=32)))])


def test_the_stack_leaves_the_policies_as_they_were() -> None:
    """A forward through the stacked tensors puts every policy's own parameters back (a shared
    extractor is registered under two names)."""
    ppo = model(config("frame_attention"))
    before = [p for p in ppo.policy.parameters()]
    stacked = StackedPolicies([ppo])
    obs = torch.zeros(1, 4, *ppo.observation_space.shape)
    values, log_prob, _ = stacked.evaluate_actions(obs, torch.zeros(1, 4, dtype=torch.long))
    (values.sum() + log_prob.sum()).backward()
    assert all(p is q and p.is_leaf for p, q in zip(ppo.policy.parameters(), before, strict=True))
    assert all(p.grad is not None for p in stacked.params)


# --- jobs trained as a group (fa_cli.training.group_run), on real SQLite queues ------------------------

NO_HEARTBEAT = {"lease_seconds": 600.0, "heartbeat_seconds": 599.0}  # no heartbeat within these short runs


def tiny_job(seed: int) -> JobConfig:
    """Rollouts of 2 envs x 64 steps; evals and checkpoints at 256 and 512."""
    return JobConfig(env_id="LunarLanderContinuous-v3", n_envs=2, normalize=True, timesteps=512, eval_points=2,
                     eval_episodes=1, seed=seed, phase="group", ppo={"n_steps": 64, "batch_size": 64, "n_epochs": 2})


def queued(url: str, seeds: list[int]):
    from fa_cli import queue
    from fa_cli.planning.spec import PlannedJob
    from fa_cli.db.engine import open_store

    store = open_store(url)
    queue.add_jobs(store, [PlannedJob.of(tiny_job(s)) for s in seeds])
    return store


def final(store, job_id: int, step: int = 512):
    from fa_cli.checkpoints import format as codec
    from fa_cli.checkpoints import storage

    blob, sha256 = storage.load_checkpoint(store, job_id, step)
    return codec.unpack_checkpoint(blob, sha256, job_id=job_id, step=step)


def policy_weights(checkpoint) -> torch.Tensor:
    return torch.cat([t.flatten() for t in checkpoint.parameters["policy"].values()])


def assert_same_run(a, b) -> None:
    """Two final checkpoints of one job: the same RNG states (so the same draws), counters and weights."""
    assert torch.equal(a.rng["torch"], b.rng["torch"])
    assert a.rng["numpy"][1].tolist() == b.rng["numpy"][1].tolist() and a.rng["python"] == b.rng["python"]
    assert a.state["ppo"] == b.state["ppo"]
    assert relative(policy_weights(a), policy_weights(b)) < 1e-5


def test_a_group_of_jobs_ends_as_each_job_alone(tmp_path) -> None:
    from fa_cli import queue
    from fa_cli.training.group_run import run_group
    from fa_cli.states import Outcome
    from fa_cli.training.run import run_job

    grouped_store = queued(f"sqlite:///{tmp_path / 'grouped.sqlite'}", [3, 4])
    jobs = [queue.claim(grouped_store, "test") for _ in range(2)]
    assert run_group(grouped_store, jobs, **NO_HEARTBEAT) == [Outcome.DONE, Outcome.DONE]
    alone_store = queued(f"sqlite:///{tmp_path / 'alone.sqlite'}", [3, 4])
    for _ in range(2):
        assert run_job(alone_store, queue.claim(alone_store, "test"), **NO_HEARTBEAT) is Outcome.DONE
    for job in jobs:
        assert_same_run(final(grouped_store, job.id), final(alone_store, job.id))
        # The ppo rows, per-module gradient norms included, and the evals are the solo run's.
        for kind in ("ppo", "eval"):
            mine, theirs = metric_rows(grouped_store, job.id, kind), metric_rows(alone_store, job.id, kind)
            assert [r[0] for r in mine] == [r[0] for r in theirs] and mine
            assert [r[1] for r in mine] == pytest.approx([r[1] for r in theirs], rel=1e-4)
        ours, solo = metric_rows(grouped_store, job.id, "ppo")[-1][2]["keys"], metric_rows(alone_store, job.id, "ppo")[-1][2]["keys"]
        assert ours.keys() == solo.keys() and "grad/critic_norm" in ours
        for key in ("train/value_loss", "train/approx_kl", "grad/critic_norm", "grad/actor_norm_clipped", "grad/clip_factor"):
            # (None where an update had no sampled minibatch: every 8th is measured)
            assert [v is None for v in ours[key]] == [v is None for v in solo[key]], key
            assert [v for v in ours[key] if v is not None] == pytest.approx([v for v in solo[key] if v is not None], rel=1e-3), key


def metric_rows(store, job_id: int, kind: str) -> list:
    from sqlalchemy import select

    from fa_cli.db.models import Metric

    with store.read() as conn:
        return [tuple(r) for r in conn.execute(select(Metric.timestep, Metric.value, Metric.data)
                                               .where(Metric.job_id == job_id, Metric.kind == kind).order_by(Metric.id))]


@pytest.mark.slow
def test_a_cancelled_job_leaves_its_group_and_resumes_in_another(tmp_path, db_url) -> None:
    """Of a group of two, one is cancelled at its first checkpoint and the other finishes; retried, the
    cancelled one resumes from its checkpoint in a group with a fresh job, and ends at exactly its
    budget as it ends trained straight through alone."""
    from fa_cli import queue
    from fa_cli.checkpoints import storage
    from fa_cli.training.group_run import run_group
    from fa_cli.states import Outcome
    from fa_cli.training.run import run_job

    store = queued(db_url, [3, 4])
    first, second = (queue.claim(store, "test") for _ in range(2))
    assert queue.cancel(store, [first.id]) == (0, 1)  # running: seen at its first checkpoint
    assert run_group(store, [first, second], **NO_HEARTBEAT) == [Outcome.CANCELLED, Outcome.DONE]
    assert storage.checkpoint_steps(store, first.id) == [256]
    assert queue.retry(store, [first.id]) == 1
    queue.add_jobs(store, [planned(tiny_job(5))])
    resumed, fresh = (queue.claim(store, "test") for _ in range(2))
    assert resumed.id == first.id and resumed.checkpoint_step == 256 and fresh.checkpoint_step is None
    assert run_group(store, [resumed, fresh], **NO_HEARTBEAT) == [Outcome.DONE, Outcome.DONE]
    assert storage.checkpoint_steps(store, resumed.id) == [512]

    straight_store = queued(f"sqlite:///{tmp_path / 'straight.sqlite'}", [3])
    assert run_job(straight_store, queue.claim(straight_store, "test"), **NO_HEARTBEAT) is Outcome.DONE
    resumed_end, straight_end = final(store, resumed.id), final(straight_store, 1)
    # A resume starts fresh episodes, so the weights differ from then on; the RNG draws do not.
    assert torch.equal(resumed_end.rng["torch"], straight_end.rng["torch"])
    assert resumed_end.state["ppo"] == straight_end.state["ppo"]


def test_an_unconvertible_checkpoint_fails_its_own_job_of_a_group_and_the_others_train(tmp_path) -> None:
    """A job of a group whose checkpoint is an old one `fa upgrade` could not convert is failed for
    good, in one line that names it and the way out; its sibling trains to its budget as if alone."""
    from fa_cli import queue
    from fa_cli.states import Outcome
    from fa_cli.training.group_run import run_group
    from test_checkpoints import hostile_variants, pack_legacy, small, trained

    store = queued(f"sqlite:///{tmp_path / 'runs.sqlite'}", [3, 4])
    old, fine = (queue.claim(store, "test") for _ in range(2))
    legacy = pack_legacy(*trained(small(), 128), step=128, job_id=old.id, attempt=1)
    assert queue.record_progress(store, old, step=256, metrics=[], checkpoint=hostile_variants(legacy, tmp_path / "pwned")["rng.pkl"]).held
    queue.release(store, old)
    old = queue.claim(store, "test")
    assert old.checkpoint_step == 256
    notices: list[tuple[str, int]] = []
    ended: list[int] = []
    outcomes = run_group(store, [old, fine], on_notice=lambda line, job_id: notices.append((line, job_id)),
                         on_end=ended.append, **NO_HEARTBEAT)
    assert outcomes == [Outcome.FAILED, Outcome.DONE] and ended == [old.id, fine.id]
    assert [job_id for _, job_id in notices] == [old.id] and "`fa retry 1 --from-scratch`" in notices[0][0]
    rows = job_rows(store)
    assert rows[old.id] == ("failed", 1, notices[0][0]) and rows[fine.id][:2] == ("done", 1)
    alone = queued(f"sqlite:///{tmp_path / 'alone.sqlite'}", [4])
    (only,) = [queue.claim(alone, "test")]
    run_job_alone(alone, only)
    assert_same_run(final(store, fine.id), final(alone, only.id))
    assert not (tmp_path / "pwned").exists()


def job_rows(store) -> dict:
    from sqlalchemy import select

    from fa_cli.db.models import Job

    with store.read() as conn:
        return {r.id: (r.status, r.attempts, r.error) for r in conn.execute(select(Job.id, Job.status, Job.attempts, Job.error))}


def run_job_alone(store, job) -> None:
    from fa_cli.states import Outcome
    from fa_cli.training.run import run_job

    assert run_job(store, job, **NO_HEARTBEAT) is Outcome.DONE


def planned(cfg: JobConfig):
    from fa_cli.planning.spec import PlannedJob

    return PlannedJob.of(cfg)


# --- fa work with engine = "grouped": real worker processes ----------------------------------

GROUPED_SPEC = """
[defaults]
eval_points = 4
eval_episodes = 1
n_envs = 2
ppo = {{ n_steps = 128, batch_size = 64, n_epochs = 2 }}

[[phase]]
name = "grouped"
engine = "grouped"
env = "LunarLanderContinuous-v3"
arch = ["mlp", "frame_attention"]
frame_stack = 2
seeds = [0, 1, 2]
timesteps = {timesteps}
"""
FAST_LEASE = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"]


def plan_grouped(tmp_path, db: str, timesteps: int) -> None:
    from conftest import run_fa

    spec = tmp_path / "spec.toml"
    spec.write_text(GROUPED_SPEC.format(timesteps=timesteps))
    result = run_fa("plan", str(spec), "--db", db)
    assert result.returncode == 0, result.stderr


def job_table(db: str) -> list:
    from sqlalchemy import select

    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Job

    store = open_store(db, create=False)
    try:
        with store.read() as conn:
            return conn.execute(select(Job.id, Job.arch, Job.status, Job.steps_done, Job.timesteps, Job.attempts)
                                .order_by(Job.id)).all()
    finally:
        store.dispose()


def attempt_rows(db: str) -> list:
    from sqlalchemy import select

    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Attempt

    store = open_store(db, create=False)
    try:
        with store.read() as conn:
            return conn.execute(select(Attempt.job_id, Attempt.outcome, Attempt.provenance).order_by(Attempt.id)).all()
    finally:
        store.dispose()


@pytest.mark.slow
def test_fa_work_trains_the_seeds_of_a_condition_as_one_group_and_resumes_each_after_kill_9(tmp_path, db_url) -> None:
    """A worker claims the three seeds of a condition together (the other arch's seeds are a group of
    their own); killed with -9 after a checkpoint, the next worker resumes every job from its own
    checkpoint, and each ends at exactly its budget with each eval point once."""
    import os
    import signal
    import subprocess
    import time

    from sqlalchemy import select

    from conftest import FA, REPO, run_fa, wait_for
    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Metric

    db = db_url
    plan_grouped(tmp_path, db, timesteps=2048)  # rollouts of 256, evals at 512, 1024, 1536, 2048
    worker = subprocess.Popen([*FA, "work", "--db", db, "--workers", "1", *FAST_LEASE], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    wait_for(lambda: any(r.steps_done >= 512 for r in job_table(db)), what="a first checkpoint")
    os.killpg(worker.pid, signal.SIGKILL)
    worker.wait()
    killed = job_table(db)
    assert [r.status for r in killed[:3]] == ["running"] * 3  # the first condition's three seeds, claimed together
    time.sleep(3.5)  # the dead worker's leases expire
    finished = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", *FAST_LEASE)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    rows = job_table(db)
    assert all(r.status == "done" and r.steps_done == r.timesteps == 2048 for r in rows), rows
    assert [r.attempts for r in rows] == [2, 2, 2, 1, 1, 1]
    store = open_store(db, create=False)
    try:
        with store.read() as conn:
            for r in rows:
                steps = conn.execute(select(Metric.timestep).where(Metric.job_id == r.id, Metric.kind == "eval")
                                     .order_by(Metric.id)).scalars().all()
                assert steps == [512, 1024, 1536, 2048]  # each once, none missing
    finally:
        store.dispose()
    groups = [(a.job_id, a.provenance["engine"], a.provenance["group"]) for a in attempt_rows(db)]
    assert {tuple(g) for _, _, g in groups} == {(1, 2, 3), (4, 5, 6)}
    assert {e for _, e, _ in groups} == {"grouped"}


def test_siblings_are_the_claimable_jobs_that_differ_only_in_the_seed(tmp_path) -> None:
    from dataclasses import replace

    from fa_cli import queue
    from fa_cli.planning.spec import PlannedJob
    from fa_cli.db.engine import open_store

    store = open_store(f"sqlite:///{tmp_path / 'runs.sqlite'}")
    base = replace(tiny_job(0), engine="grouped")
    others = [replace(base, seed=1), replace(base, arch="frame_attention", seed=2), replace(base, seed=3, timesteps=1024),
              replace(base, seed=4, phase="elsewhere"), replace(base, seed=5), replace(base, seed=6)]
    queue.add_jobs(store, [PlannedJob.of(c) for c in [base, *others]])
    first = queue.claim(store, "test")
    siblings = queue.claim_siblings(store, "test", first, 3)
    # Another arch or budget is another run; another phase label is not.
    assert [j.config.seed for j in siblings] == [1, 4, 5]
    assert all(j.attempt == 1 and j.owner == "test" for j in siblings)
    assert [j.config.seed for j in queue.claim_siblings(store, "test", first, 3)] == [6]  # the rest, once
    assert first.config.engine == "grouped" and first.config.key == replace(base, engine="sb3").key


def test_a_sibling_whose_row_cannot_be_trained_is_left_for_its_own_claim(tmp_path, db_url) -> None:
    """A queued seed whose config fa cannot read (a newer fa's key; on SQLite, not JSON at all) is
    no sibling: the group is claimed without it, and its own claim fails it in one line."""
    from dataclasses import replace

    from sqlalchemy import text

    from fa_cli import queue
    from fa_cli.db.engine import open_store
    from fa_cli.planning.spec import PlannedJob

    store = open_store(db_url)
    base = replace(tiny_job(0), engine="grouped")
    queue.add_jobs(store, [PlannedJob.of(replace(base, seed=s)) for s in range(4)])
    with store.write() as conn:
        if store.is_sqlite:
            conn.execute(text("UPDATE jobs SET config = json_set(config, '$.newer_field', 1) WHERE id = 2"))
            conn.execute(text("UPDATE jobs SET config = 'not json {' WHERE id = 3"))
        else:
            conn.execute(text("UPDATE jobs SET config = (config::jsonb || '{\"newer_field\": 1}')::json WHERE id IN (2, 3)"))
    first = queue.claim(store, "test")
    assert [j.id for j in queue.claim_siblings(store, "test", first, 3)] == [4]
    for job_id in (2, 3):
        bad = queue.claim(store, "test")
        assert bad.id == job_id and bad.invalid is not None and "\n" not in bad.invalid
    store.dispose()


def test_a_group_checkpoints_between_eval_points_when_checkpoints_are_due(tmp_path) -> None:
    """With checkpoint_seconds, each job also checkpoints at the rollout boundaries between its eval
    points (0 s: at every one), without evaluating there, as run_job does."""
    from dataclasses import replace

    from fa_cli import queue
    from fa_cli.training.group_run import run_group
    from fa_cli.planning.spec import PlannedJob
    from fa_cli.states import Outcome
    from fa_cli.db.engine import open_store

    store = open_store(f"sqlite:///{tmp_path / 'runs.sqlite'}")
    queue.add_jobs(store, [PlannedJob.of(replace(tiny_job(s), timesteps=512, eval_points=1)) for s in (3, 4)])
    jobs = [queue.claim(store, "test") for _ in range(2)]
    taken: list[int] = []
    outcomes = run_group(store, jobs, checkpoint_seconds=0.0, on_checkpoint=taken.append, **NO_HEARTBEAT)
    assert outcomes == [Outcome.DONE, Outcome.DONE]
    assert sorted(taken) == sorted([128, 256, 384, 512] * 2)
    for job in jobs:
        assert [r[0] for r in metric_rows(store, job.id, "eval")] == [512]


LONG_EVAL_SPEC = """
[defaults]
eval_points = 1
eval_episodes = 300
n_envs = 1
ppo = { n_steps = 64, batch_size = 32 }

[[phase]]
name = "grouped"
engine = "grouped"
env = "LunarLanderContinuous-v3"
arch = "mlp"
seeds = [0, 1]
timesteps = 64
"""


@pytest.mark.slow  # two real fa work processes; two long evaluations, one after the other
def test_a_group_under_a_short_lease_loses_no_job_through_long_evals(tmp_path, db_url) -> None:
    """While one job of a group builds, resumes or evaluates (300 episodes), no rollout of the other
    sends heartbeats: each job's own lease thread keeps it, so a second fa work that would take over
    any lapsed lease finds nothing, and each job ends done in one attempt."""
    import os
    import subprocess

    from conftest import FA, REPO, run_fa, wait_for

    spec = tmp_path / "spec.toml"
    spec.write_text(LONG_EVAL_SPEC)
    assert run_fa("plan", str(spec), "--db", db_url).returncode == 0
    first = subprocess.Popen([*FA, "work", "--workers", "1", "--exit-when-empty", *FAST_LEASE, "--db", db_url], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "COLUMNS": "200"})
    wait_for(lambda: [r.status for r in job_table(db_url)] == ["running"] * 2, what="the group's claim")
    second = subprocess.run([*FA, "work", "--workers", "1", "--exit-when-empty", *FAST_LEASE, "--db", db_url], cwd=REPO,
                            capture_output=True, text=True, timeout=600, env={**os.environ, "COLUMNS": "200"})
    out, _ = first.communicate(timeout=600)
    assert first.returncode == 0 and second.returncode == 0, out + second.stdout + second.stderr
    assert [(r.status, r.steps_done, r.attempts) for r in job_table(db_url)] == [("done", 64, 1)] * 2, out + second.stdout
    assert [(a.job_id, a.outcome, a.provenance["group"]) for a in attempt_rows(db_url)] == [
        (1, "done", [1, 2]), (2, "done", [1, 2])], out + second.stdout
