"""KEY=VALUE filters: SQL on the job columns selects what the config test selects; fa prioritize reorders the queue."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from sqlalchemy import select, update
from typer.testing import CliRunner

from fa_cli import queue
from fa_cli.cli import app
from fa_cli.config import JobConfig
from fa_cli.errors import FilterError
from fa_cli.planning.filters import parse_filters
from fa_cli.planning.spec import expand_spec
from fa_cli.db.engine import open_store
from fa_cli.db.models import Job

runner = CliRunner()

GRID_SPEC = """
[defaults]
seeds = [0, 1]
timesteps = 1024
n_envs = 2
ppo = { n_steps = 128, batch_size = 64 }

[[phase]]
name = "clean"
env = "LunarLanderContinuous-v3"
arch = ["mlp", "frame_attention"]
frame_stack = [1, 4]

[[phase]]
name = "noise"
env = "LunarLanderContinuous-v3"
arch = ["mlp", "frame_attention"]
frame_stack = 4
noise = { type = ["uniform", "gaussian"], dims = [10, 20] }

[[phase]]
name = "ramp-additive"
env = "LunarLanderContinuous-v3"
arch = "mlp"
frame_stack = 4
noise = { type = "ramp", dims = 8, mode = "corrupt" }
"""

# A control: the same noise label as the noise phase's uniform-20, a condition of its own.
CONTROL_PHASE = """
[[phase]]
name = "control"
env = "LunarLanderContinuous-v3"
arch = "frame_attention"
frame_stack = 4
noise = { type = "uniform", dims = 20, scale = 0.1 }
normalize = true
grad_clip = "per_module"
"""

CASES = [
    [],
    ["arch=mlp"],
    ["noise=clean"],
    ["noise=uniform-20"],
    ["noise=uniform-20", "noise=gaussian-10"],
    ["noise=ramp-8-corrupt"],
    ["noise=ramp-8"],  # the append reading was not planned: nothing
    ["noise_type=ramp", "noise_mode=corrupt"],
    ["dims=20", "arch=frame_attention"],
    ["frame_stack=1"],
    ["seed=1", "phase=noise"],
    ["env=LunarLanderContinuous-v3", "phase=clean", "phase=ramp-additive"],
    ["variant=none", "noise=uniform-20"],
    ["variant=normalize+clip-per-module+noise-x0.1"],
    ["variant=normalize"],  # not a variant that was planned: nothing
]


def planned_db(url: str, tmp_path: Path, spec_text: str = GRID_SPEC) -> list[tuple[int, JobConfig]]:
    spec = tmp_path / "grid.toml"
    spec.write_text(spec_text)
    store = open_store(url)
    queue.add_jobs(store, expand_spec(spec))
    with store.read() as conn:
        return [(row.id, JobConfig.from_dict(row.config)) for row in conn.execute(select(Job.id, Job.config))]


def test_sql_clause_selects_exactly_what_the_config_test_selects(db_url: str, tmp_path: Path) -> None:
    jobs = planned_db(db_url, tmp_path, GRID_SPEC + CONTROL_PHASE)
    assert len(jobs) == 8 + 16 + 2 + 2
    store = open_store(db_url)
    for items in CASES:
        filters = parse_filters(items)
        expected = {job_id for job_id, config in jobs if filters.matches(config)}
        with store.read() as conn:
            selected = set(conn.execute(select(Job.id).where(filters.clause())).scalars())
        assert selected == expected, items
    assert len({job_id for job_id, c in jobs if parse_filters(["noise=uniform-20"]).matches(c)}) == 4 + 2  # controls too
    assert not any(parse_filters(["noise=ramp-8"]).matches(c) for _, c in jobs)
    controls = {job_id for job_id, c in jobs if parse_filters(["variant=normalize+clip-per-module+noise-x0.1"]).matches(c)}
    assert len(controls) == 2 and len({job_id for job_id, c in jobs if parse_filters(["noise=uniform-20"]).matches(c)} - controls) == 4


@pytest.mark.parametrize(
    "item, words",
    [
        ("arch", "expected KEY=VALUE"),
        ("colour=red", "unknown key 'colour'"),
        ("seed=one", "seed takes an integer"),
        ("noise=uniform", "TYPE-DIMS[-corrupt]"),
        ("noise=none-3", "TYPE-DIMS[-corrupt]"),
        ("noise=uniform-20-sideways", "TYPE-DIMS[-corrupt]"),
        ("variant=50%", "tags joined by '+'"),
    ],
)
def test_malformed_filters_name_the_option_and_the_fix(item: str, words: str) -> None:
    with pytest.raises(FilterError) as info:
        parse_filters([item], option="--where")
    assert words in str(info.value) and str(info.value).startswith(f"--where {item!r}")


def test_prioritize_reorders_claims_and_leaves_finished_jobs_alone(db_url: str, tmp_path: Path) -> None:
    jobs = planned_db(db_url, tmp_path)
    store = open_store(db_url)
    done_id = jobs[0][0]
    with store.write() as conn:
        conn.execute(update(Job).where(Job.id == done_id).values(status="done"))
    result = runner.invoke(app, ["prioritize", "--where", "noise=uniform-20", "--priority", "7", "--db", db_url])
    assert result.exit_code == 0 and "set priority 7 on 4 unfinished job(s)" in result.output
    result = runner.invoke(app, ["prioritize", str(done_id), "--priority", "9", "--db", db_url])
    assert result.exit_code == 0 and "on 0 unfinished" in result.output
    uniform_20 = sorted(i for i, c in jobs if c.noise.label == "uniform-20")
    claimed = [queue.claim(store, "w").id for _ in range(5)]
    assert claimed[:4] == uniform_20  # the new priority first, equal ones by id
    assert claimed[4] == min(i for i, _ in jobs if i != done_id and i not in uniform_20)
    with store.read() as conn:
        priorities = dict(conn.execute(select(Job.id, Job.priority)).all())
    assert priorities[done_id] == 0
    assert {i for i, p in priorities.items() if p == 7} == set(uniform_20)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--priority", "3"], "name job ids or pass --where"),
        (["--where", "dims=x", "--priority", "3"], "dims takes an integer"),
        (["999", "--priority", "3"], "no job with id 999"),
        (["--where", "seed=0"], "Missing option '--priority'"),
    ],
)
def test_prioritize_bad_input_is_one_line_and_changes_nothing(sqlite_url: str, tmp_path: Path, args, words) -> None:
    planned_db(sqlite_url, tmp_path)
    result = runner.invoke(app, ["prioritize", *args, "--db", sqlite_url])
    assert result.exit_code == 2 and words in result.output and "Traceback" not in result.output
    with open_store(sqlite_url).read() as conn:
        assert set(conn.execute(select(Job.priority)).scalars()) == {0}


def test_every_filter_key_has_a_case() -> None:
    from fa_cli.planning.filters import FILTER_KEYS

    used = {item.partition("=")[0] for item in itertools.chain.from_iterable(CASES)}
    assert used == set(FILTER_KEYS)
