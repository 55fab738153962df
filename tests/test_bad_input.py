"""Bad input, as a hostile user would give it: one line on stderr, exit 2, nothing changed.

Each case here first reproduced a traceback, a hang or a job that planned and then failed every
attempt; the spec checks run in-process through expand_spec or Typer's CliRunner (no subprocess).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fa_cli import config as limits
from fa_cli.cli import app
from fa_cli.watch.progress import duration, parse_duration
from fa_cli.queue import queue_counts
from fa_cli.errors import SpecError
from fa_cli.planning.spec import expand_spec
from fa_cli.db.engine import open_store

runner = CliRunner()

LUNAR = 'env = "LunarLanderContinuous-v3"\n'
HEAD = '[[phase]]\nname = "p"\n' + LUNAR


def write(tmp_path: Path, text: str | bytes, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def phase(*lines: str, arch: str = "mlp") -> str:
    return HEAD + f'arch = "{arch}"\n' + "".join(line + "\n" for line in lines)


def assert_one_line(result, *expected: str, code: int = 2) -> str:
    """Exit ``code``, one line starting with ``error:``, no traceback; returns the line."""
    output = result.output
    assert result.exit_code == code, output
    assert "Traceback" not in output, output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1, output
    assert lines[0].startswith("error: "), output
    for text in expected:
        assert text in lines[0], output
    return lines[0]


def spec_error(path: Path) -> str:
    with pytest.raises(SpecError) as info:
        expand_spec(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message, message
    return message


# --- tracebacks and hangs on bad input ---------------------------------------------------------

TRACEBACKS = [
    # (spec lines, what the message must say)
    (['ppo = { n_steps = 0 }'], "ppo.n_steps"),  # ZeroDivisionError
    (['ppo = { n_steps = "x" }'], "ppo.n_steps"),  # ValueError
    (['seeds = 9223372036854775807'], f"{limits.MAX_SEEDS:,}"),  # MemoryError
    (['timesteps = 9223372036854775807'], f"{limits.MAX_TIMESTEPS:,}"),  # OverflowError at insert
    (['noise = { type = "uniform", dims = [1000000000] }'], f"{limits.MAX_NOISE_DIMS:,}"),  # 8 GB, no answer
    (['frame_stack = 1000000'], f"{limits.MAX_FRAME_STACK:,}"),
    (['n_envs = 1000000'], f"{limits.MAX_N_ENVS:,}"),
    (['frame_stack = 64', 'noise = { type = "uniform", dims = [4000] }'], f"{limits.MAX_OBS_WIDTH:,}"),
    (['ppo = { n_steps = 1000000 }'], f"{limits.MAX_ROLLOUT_STEPS:,}"),
    (['frame_stack = 64', 'noise = { type = "uniform", dims = [200] }', 'ppo = { n_steps = 8192 }'],
     f"{limits.MAX_ROLLOUT_VALUES:,}"),
    (['eval_points = 1000000000000'], f"{limits.MAX_EVAL_POINTS:,}"),
    (['eval_episodes = 1000000000000'], f"{limits.MAX_EVAL_EPISODES:,}"),
    (['max_attempts = 1000000000000'], f"{limits.MAX_ATTEMPTS:,}"),
    (['seeds = [0, 9223372036854775807]'], f"{limits.MAX_SEED:,}"),
    (['priority = 9223372036854775807'], f"{limits.MAX_DB_INT:,}"),
    (['ppo = { policy_kwargs = { net_arch = [1000000000] } }'], f"{limits.MAX_PARAMETERS:,}"),
    (['ppo = { learning_rate = nan }'], "ppo.learning_rate"),
    (['ppo = { gamma = inf }'], "ppo.gamma"),
]


@pytest.mark.parametrize(("lines", "expected"), TRACEBACKS, ids=[case[0][-1][:40] for case in TRACEBACKS])
def test_sizes_and_bad_values_are_one_line_spec_errors(tmp_path: Path, lines: list[str], expected: str) -> None:
    message = spec_error(write(tmp_path, phase(*lines)))
    assert expected in message, message


def test_too_many_jobs_is_refused_before_expanding(tmp_path: Path) -> None:
    path = write(tmp_path, phase('seeds = 10000', 'frame_stack = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]'))
    assert f"{limits.MAX_PLANNED_JOBS:,}" in spec_error(path)


def test_cli_plan_of_a_huge_spec_is_one_line_and_stores_nothing(tmp_path: Path, sqlite_url: str) -> None:
    for n, (lines, expected) in enumerate(TRACEBACKS[:5]):
        path = write(tmp_path, phase(*lines), f"bad{n}.toml")
        assert_one_line(runner.invoke(app, ["plan", str(path), "--db", sqlite_url]), expected)
    assert not Path(sqlite_url.removeprefix("sqlite:///")).exists()  # nothing was even created


def test_overrides_on_the_command_line_are_bounded_too(tmp_path: Path) -> None:
    path = write(tmp_path, phase())
    assert_one_line(runner.invoke(app, ["plan", str(path), "--dry-run", "--seeds", "9223372036854775807"]), "seeds")
    assert_one_line(runner.invoke(app, ["plan", str(path), "--dry-run", "--timesteps", str(2**63)]), "timesteps")


def test_a_spec_that_is_not_utf8_is_one_line(tmp_path: Path) -> None:
    path = write(tmp_path, b'[[phase]]\nname = "caf\xe9"\nenv = "LunarLanderContinuous-v3"\narch = "mlp"\n')
    message = spec_error(path)
    assert "UTF-8" in message and "byte 0xe9" in message
    assert_one_line(runner.invoke(app, ["plan", str(path), "--dry-run"]), "UTF-8")


def test_a_spec_nested_too_deep_is_one_line(tmp_path: Path) -> None:
    path = write(tmp_path, phase("ppo = { policy_kwargs = { x = " + "[" * 5000 + "]" * 5000 + " } }"))
    spec_error(path)


def test_a_database_url_with_a_bad_port_is_one_line() -> None:
    url = "postgresql+psycopg://postgres@127.0.0.1:notaport/x"
    for args in (["status", "--db", url], ["work", "--db", url], ["retry", "1", "--db", url]):
        assert_one_line(runner.invoke(app, args), "notaport")


@pytest.mark.parametrize("job", ["1180591620717411303424", str(2**63), str(2**31)])
def test_job_ids_beyond_any_column_are_no_such_job(db_url: str, tmp_path: Path, job: str) -> None:
    path = write(tmp_path, phase())
    assert runner.invoke(app, ["plan", str(path), "--db", db_url]).exit_code == 0
    before = queue_counts(open_store(db_url))
    for args in (["retry", job], ["cancel", job], ["render-policy", job], ["cancel", "1", job],
                 ["render-policy", "1", "--side-by-side", job], ["render-policy", "1", "--checkpoint", job]):
        line = assert_one_line(runner.invoke(app, [*args, "--db", db_url]))
        assert job in line, line
    assert queue_counts(open_store(db_url)) == before


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["retry", "abc"], "fa retry --help"),
        (["work", "--workers", "0"], "--workers"),
        (["work", "--workers", "1000000"], "1024"),  # a million processes
        (["report", "--smooth", str(10**20)], "--smooth"),  # OverflowError in the moving average
        (["report", "--metric", "foo"], "--metric"),
        (["frobnicate"], "frobnicate"),
        (["--bogus"], "--bogus"),
        (["status", "--bogus"], "--bogus"),
        (["plan"], "spec"),
    ],
)
def test_typer_usage_errors_are_one_line_like_fa_errors(args: list[str], expected: str) -> None:
    line = assert_one_line(runner.invoke(app, args), expected)
    assert "--help" in line and "╭" not in line


@pytest.mark.parametrize(("value", "expected"), [("2x", "is not a duration"), ("0m", "no time at all"), ("", "not a duration")])
def test_a_bad_stop_after_is_one_line_before_any_database_is_touched(tmp_path: Path, value: str, expected: str) -> None:
    db = tmp_path / "never.sqlite"
    assert_one_line(runner.invoke(app, ["work", "--stop-after", value, "--db", str(db)]), f"--stop-after: {value!r}", expected)
    assert not db.exists()


def test_durations_read_back_what_fa_writes() -> None:
    assert [parse_duration(t) for t in ("2h30m", "90m", "45s", "1.5h", "1h05m30s", duration(9000.0))] == [
        9000.0, 5400.0, 45.0, 5400.0, 3930.0, 9000.0]


def test_help_and_no_arguments_still_show_help() -> None:
    assert "Usage" in runner.invoke(app, []).output
    result = runner.invoke(app, ["plan", "--help"])
    assert result.exit_code == 0 and "Curriculum spec" in result.output


# --- accepted at plan time, failing every attempt at work time -----------------------------------

WORK_TIME = [
    (['ppo = { bogus_kw = 1 }'], "ppo.bogus_kw"),
    (['ppo = { batch_size = 0 }'], "ppo.batch_size"),
    (['ppo = { batch_size = 1 }'], "batch_size"),  # SB3's own assertion (normalize_advantage)
    (['ppo = { learning_rate = "fast" }'], "ppo.learning_rate"),
    (['ppo = { n_steps = -128 }'], "ppo.n_steps"),
    (['ppo = { n_steps = 1.5 }'], "ppo.n_steps"),
    (['ppo = { use_sde = "yes" }'], "ppo.use_sde"),
    (['ppo = { seed = 3 }'], "ppo.seed"),
    (['ppo = { device = "cuda" }'], "ppo.device"),
    (['ppo = { gamma = 1.5 }'], "ppo.gamma"),
    (['ppo = { clip_range = 0 }'], "ppo.clip_range"),
    (['ppo = { policy_kwargs = { bogus = 1 } }'], "policy_kwargs.bogus"),
    (['ppo = { policy_kwargs = { net_arch = "big" } }'], "net_arch"),
    (['ppo = { policy_kwargs = { net_arch = { pi = [64, 0] } } }'], "net_arch"),
    (['ppo = { policy_kwargs = { activation_fn = "swish" } }'], "activation_fn"),
    (['ppo = { policy_kwargs = { optimizer_kwargs = { lr_decay = 1 } } }'], "optimizer_kwargs.lr_decay"),
    (['ppo = { policy_kwargs = { optimizer_kwargs = { eps = -1.0 } } }'], "optimizer_kwargs.eps"),
    (['ppo = { policy_kwargs = { optimizer_class = "SGD" } }'], "optimizer_class"),
    (['seeds = [4294967296]'], "seed"),
    (['name = "' + "x" * 129 + '"'], "128"),
    (['name = "a\\u0000b"'], "NUL"),
    (['ppo = { tensorboard_log = "a\\u0000b" }'], "NUL"),
    (['priority = 2147483648'], "priority"),
    (['max_attempts = 2147483648'], "max_attempts"),
    (['timesteps = 2147483648'], "timesteps"),
    (['attention_in = "critic"'], "attention_in"),
    (['engine = "jax"'], "engine"),
]
ARCH_TIME = [
    (['arch_kwargs = { heads = 0 }'], "heads"),
    (['arch_kwargs = { heads = "four" }'], "heads"),
    (['arch_kwargs = { heads = 3 }'], "divisible"),
    (['arch_kwargs = { d_model = 1000000000 }'], f"{limits.MAX_PARAMETERS:,}"),
    (['ppo = { policy_kwargs = { share_features_extractor = true } }'], "share_features_extractor"),
]


@pytest.mark.parametrize(("lines", "expected"), WORK_TIME, ids=[case[0][-1][:40] for case in WORK_TIME])
def test_what_would_fail_at_work_time_fails_at_plan_time(tmp_path: Path, lines: list[str], expected: str) -> None:
    text = phase(*[line for line in lines if not line.startswith("name")])
    for line in lines:
        if line.startswith("name"):
            text = text.replace('name = "p"', line)
    assert expected in spec_error(write(tmp_path, text))


@pytest.mark.parametrize(("lines", "expected"), ARCH_TIME, ids=[case[0][-1][:40] for case in ARCH_TIME])
def test_bad_arch_kwargs_fail_at_plan_time(tmp_path: Path, lines: list[str], expected: str) -> None:
    for arch in ("frame_attention", "hard_gated_attention"):
        assert expected in spec_error(write(tmp_path, phase(*lines, 'frame_stack = 4', arch=arch)))


def test_every_shipped_spec_and_edge_values_still_plan(tmp_path: Path) -> None:
    # Allowed at the edges: SB3 accepts these, so fa must too.
    path = write(tmp_path, phase(
        'ppo = { n_steps = 64, batch_size = 1, normalize_advantage = false, learning_rate = 0, clip_range_vf = 0.2,'
        ' target_kl = 0.05, gamma = 1.0, sde_sample_freq = -1, stats_window_size = 1,'
        ' policy_kwargs = { net_arch = [32], activation_fn = "relu", ortho_init = false, log_std_init = -1,'
        ' optimizer_kwargs = { eps = 1e-8, betas = [0.9, 0.99], weight_decay = 0.0 } } }',
        f'seeds = [0, {limits.MAX_SEED}]', f'priority = -{limits.MAX_DB_INT}', 'name = "' + "y" * 128 + '"',
    ).replace('name = "p"\n', ""))
    jobs = expand_spec(path)
    assert {job.config.seed for job in jobs} == {0, limits.MAX_SEED}
    for arch in ("feature_attention", "selective_attention", "hard_gated_attention"):
        assert expand_spec(write(tmp_path, phase('attention_in = "both"', 'frame_stack = 2', arch=arch)))


def test_what_plans_builds_the_same_model_at_work_time(tmp_path: Path) -> None:
    """The plan-time check and the worker agree: a spec that plans builds its real PPO."""
    from fa_cli.envs import build_vec_env
    from fa_cli.training.agent import build_model

    path = write(tmp_path, phase(
        'n_envs = 2', 'frame_stack = 2', 'noise = { type = "gaussian", dims = [3] }',
        'ppo = { n_steps = 32, batch_size = 16, policy_kwargs = { net_arch = [16] } }',
        'arch_kwargs = { d_model = 8, heads = 2, out_dim = 8, features_dim = 8 }',
        arch="frame_attention",
    ))
    config = expand_spec(path)[0].config
    venv = build_vec_env(config)
    try:
        model = build_model(config, venv)
        assert model.n_steps == 32 and model.batch_size == 16
    finally:
        venv.close()


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ('name = "' + "z" * 129 + '"', "128"),
        ('name = "a\\u0000b"', "NUL"),
        ("priority = 2147483648", "priority"),
        ("seeds = [2147483648]", "seed"),
        ("max_attempts = 2147483648", "max_attempts"),
    ],
)
def test_postgresql_only_failures_fail_on_both_databases_and_store_nothing(
    db_url: str, tmp_path: Path, line: str, expected: str
) -> None:
    good = write(tmp_path, phase(), "good.toml")
    assert runner.invoke(app, ["plan", str(good), "--db", db_url]).exit_code == 0
    before = queue_counts(open_store(db_url))
    text = phase(line) if not line.startswith("name") else phase().replace('name = "p"', line)
    bad = write(tmp_path, text, "bad.toml")
    assert_one_line(runner.invoke(app, ["plan", str(bad), "--db", db_url]), expected)
    assert queue_counts(open_store(db_url)) == before


def test_a_128_character_phase_name_plans_on_both_databases(db_url: str, tmp_path: Path) -> None:
    path = write(tmp_path, phase().replace('name = "p"', 'name = "' + "n" * 128 + '"'))
    result = runner.invoke(app, ["plan", str(path), "--db", db_url])
    assert result.exit_code == 0, result.output
    assert queue_counts(open_store(db_url)) == {"queued": 1}
