"""
Fair by construction: a grid whose runs cannot train within their budget, or would train past it, is refused before
any run starts; every algorithm of an env is evaluated on one schedule, whose cost is kept in proportion.
"""

import json
import re
import shlex
from pathlib import Path

import pytest
from conftest import compare_exit_code as exit_code

from sb3_meso.experiments import compare
from sb3_meso.experiments.arguments import parse_hyperparams
from sb3_meso.experiments.backends import _differences
from sb3_meso.experiments.evaluation import MAX_EVAL_SHARE, EvaluationPlan, evaluation_warnings, plan_evaluations
from sb3_meso.experiments.grid import build_grid, plan_grid
from sb3_meso.experiments.store import RUN_FILE
from sb3_meso.experiments.training_checks import cell_hyperparams, check_training

ENV = "Pendulum-v1"
ALGOS = ["meso", "sac", "td3", "ppo"]
# The grid of the report: the zoo's TD3 waits 10000 steps before learning, its PPO collects 4 x 1024 steps per update
SHORT_GRID = ["--algos", *ALGOS, "--envs", ENV, "--seeds", "0", "1", "--n-timesteps", "3000"]
# What makes that grid train: a TD3 that learns from step 1000, PPO rollouts of 4 x 750 steps
SHORT_GRID_FIXES = ["--hyperparams", "td3:learning_starts=1000", "ppo:n_steps=750"]


def grid(budget: int, overrides: list[str] | None = None, algos: list[str] = ALGOS) -> list:
    return build_grid(
        algos,
        [ENV],
        {algo: [0, 1] for algo in algos},
        {ENV: budget},
        {ENV: 1},
        hyperparams=parse_hyperparams(overrides, algos),
    )


@pytest.mark.timeout(300)
def test_runs_that_cannot_train_within_the_budget_are_refused_before_compute(tmp_path, capsys, no_runs):
    results = tmp_path / "results"
    assert exit_code([*SHORT_GRID, "--results-dir", str(results)]) == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out
    # named: the algorithm, the env, the setting and its value, and how to change it
    assert "td3 on Pendulum-v1 cannot train within its budget: its learning_starts is 10000, not below its 3000" in out
    assert "--hyperparams td3:learning_starts=" in out and "--n-timesteps 20000" in out and "--allow-untrained" in out
    assert "ppo on Pendulum-v1 cannot train within its budget: its rollouts are n_steps 1024 x n_envs 4 = 4096" in out
    assert "--hyperparams ppo:n_steps=750" in out
    assert "meso on" not in out and "sac on" not in out
    assert no_runs == [] and not results.exists()


@pytest.mark.timeout(300)
def test_allow_untrained_runs_them_anyway_with_a_warning(tmp_path, capsys, no_runs):
    assert exit_code([*SHORT_GRID, "--allow-untrained", "--results-dir", str(tmp_path / "results")]) == 0
    out = capsys.readouterr().out
    assert "td3 on Pendulum-v1 will not train within its budget" in out and "run anyway (--allow-untrained)" in out
    assert sorted({spec.algo for spec in no_runs}) == sorted(ALGOS) and len(no_runs) == 8


@pytest.mark.timeout(300)
def test_a_grid_that_trains_runs_and_every_algorithm_has_one_evaluation_schedule(tmp_path, capsys, no_runs):
    assert exit_code([*SHORT_GRID, *SHORT_GRID_FIXES, "--results-dir", str(tmp_path / "results")]) == 0
    out = capsys.readouterr().out
    assert "warning" not in out
    # the schedule chosen, and its share, in the log
    assert "evaluation on Pendulum-v1: every 1500 steps, 1 episode each: 3 evaluations, at most 600 env steps, 20%" in out
    assert len(no_runs) == 8
    assert {(spec.eval_freq, spec.n_eval_episodes) for spec in no_runs} == {(1500, 1)}


def test_a_budget_that_is_not_a_multiple_of_the_rollout_is_refused_with_the_nearest_multiples():
    specs = grid(6000, ["td3:learning_starts=1000"])
    refusals, warnings = check_training(specs, cell_hyperparams(specs))
    (refusal,) = refusals
    assert refusal.startswith("ppo on Pendulum-v1 would train past its budget: its rollouts are n_steps 1024 x n_envs 4")
    assert "would become 8192 steps" in refusal and "the nearest are 4096 and 8192" in refusal
    assert "`n_timesteps` 4096 or `n_timesteps` 8192" in refusal and "ppo:n_steps=750" in refusal
    assert warnings == []
    # --allow-untrained is for runs that cannot train, not for runs that train past their budget
    assert check_training(specs, cell_hyperparams(specs), allow_untrained=True)[0] == refusals
    # a multiple of the rollout passes
    specs = grid(8192, ["td3:learning_starts=1000"])
    assert check_training(specs, cell_hyperparams(specs)) == ([], [])


def test_the_zoos_own_budget_is_a_warning_not_a_refusal():
    specs = grid(0, algos=["ppo"])  # the zoo's 1e5 steps, which its PPO trains past, to 102400
    refusals, (warning,) = check_training(specs, cell_hyperparams(specs))
    assert refusals == [] and "trains 102400 steps, past the zoo's 100000-step budget" in warning


def test_without_a_budget_every_algorithm_of_an_env_trains_the_largest_zoo_budget():
    plan = plan_grid(grid(0, algos=["meso", "ppo"]), [ENV])
    # the zoo's 20000 steps for meso, 100000 for PPO, which PPO's 4096-step rollouts take to 102400
    assert {spec.n_timesteps for spec in plan.specs} == {102400} and len(plan.specs) == 4
    assert plan.refusals == [] and not any("past the zoo's" in warning for warning in plan.warnings)
    line = plan.budgets[ENV].describe()
    assert line.startswith("budget on Pendulum-v1: 102400 steps for every algorithm (the largest zoo budget, 100000")
    assert "ppo's 4096-step collections" in line and "the zoo's budget differs for meso (20000), ppo (100000)" in line
    # a given budget is every algorithm's; the zoo's budgets it replaces are named with it
    plan = plan_grid(grid(8192, ["td3:learning_starts=1000"]), [ENV])
    assert {spec.n_timesteps for spec in plan.specs} == {8192}
    assert plan.budgets[ENV].describe() == (
        "budget on Pendulum-v1: 8192 steps for every algorithm (`n_timesteps` as given); the zoo's budget differs for "
        "meso (20000), ppo (100000), sac (20000), td3 (20000)"
    )


@pytest.mark.timeout(300)
def test_compare_names_the_algorithms_whose_zoo_budget_differs(tmp_path, capsys, no_runs):
    argv = ["--algos", "meso", "ppo", "--envs", ENV, "--seeds", "0", "--no-save-models", "--n-workers", "2"]
    assert exit_code([*argv, "--results-dir", str(tmp_path / "results")]) == 0
    out = capsys.readouterr().out
    assert "the zoo's budget differs for meso (20000), ppo (100000)" in out and "give --n-timesteps to choose" in out
    assert {spec.n_timesteps for spec in no_runs} == {102400}


def test_an_off_policy_collection_past_the_budget_is_refused():
    specs = grid(1000, ["sac:train_freq=64"], algos=["sac"])
    (refusal,) = check_training(specs, cell_hyperparams(specs))[0]
    assert "train_freq 64 x n_envs 1 = 64 steps between updates" in refusal and "960 and 1024" in refusal


def test_a_variant_is_told_to_change_its_own_setting():
    specs = build_grid(
        [], [ENV], {"td3-late": [0]}, {ENV: 3000}, {ENV: 1}, variants={"td3-late": ("td3", {"learning_starts": 5000})}
    )
    (refusal,) = check_training(specs, cell_hyperparams(specs))[0]
    assert refusal.startswith("td3-late on Pendulum-v1 cannot train") and "`variants` td3-late=td3:learning_starts=" in refusal


# --- the evaluation share -----------------------------------------------------------------------------------


def test_evaluation_costs_at_most_a_quarter_of_training_when_chosen():
    # the schedule the report found: every budget/20 steps, 5 episodes, 7 times the training steps
    assert EvaluationPlan(150, 5, 3000, 200).share == 7.0
    assert plan_evaluations(None, None, [ENV], {ENV: 3000}, {ENV: 200})[ENV] == EvaluationPlan(
        1500, 1, 3000, 200, frozenset({"eval_freq", "n_eval_episodes"})
    )
    # the default interval and episodes where they are within the share
    plan = plan_evaluations(None, None, [ENV], {ENV: 20_000}, {ENV: 200})[ENV]
    assert (plan.eval_freq, plan.n_eval_episodes, plan.share) == (10_000, 5, 0.15)
    # MuJoCo-like budgets with 1000-step episodes: a longer interval first, then fewer episodes
    for budget, expected in [(30_000, (5000, 1)), (100_000, (25_000, 5)), (1_000_000, (21_000, 5))]:
        plan = plan_evaluations(None, None, ["H"], {"H": budget}, {"H": 1000})["H"]
        assert (plan.eval_freq, plan.n_eval_episodes) == expected and plan.share <= MAX_EVAL_SHARE
    for budget in (2000, 3000, 5000, 12_345, 50_000, 300_000, 2_000_000):
        for limit in (200, 1000):
            for episodes in (None, 10):
                plan = plan_evaluations(None, episodes, ["E"], {"E": budget}, {"E": limit})["E"]
                assert plan.n_eval_episodes == (episodes or plan.n_eval_episodes) and plan.eval_freq <= budget
                # where even one episode at the start and one at the end do not fit, those are all there is
                if (episodes or 1) * 2 * limit <= MAX_EVAL_SHARE * budget:
                    assert plan.share <= MAX_EVAL_SHARE, (budget, limit, episodes, plan)
                else:
                    assert plan.n_evaluations == 2


def test_given_evaluation_settings_are_used_as_given_and_their_share_said():
    plan = plan_evaluations(["150"], 5, [ENV], {ENV: 3000}, {ENV: 200})[ENV]
    assert (plan.eval_freq, plan.n_eval_episodes, plan.chosen) == (150, 5, frozenset())
    assert "700% of the 3000 training steps (`eval_freq` and `n_eval_episodes` as given)" in plan.describe(ENV)
    (warning,) = evaluation_warnings({ENV: plan})
    assert "costs 700% of the 3000 training steps, above 25%" in warning
    # an interval given, the episodes chosen: fewer episodes to fit the share
    plan = plan_evaluations(["1000"], None, [ENV], {ENV: 8000}, {ENV: 200})[ENV]
    assert (plan.eval_freq, plan.n_eval_episodes) == (1000, 1) and plan.share <= MAX_EVAL_SHARE
    # ENV=N gives one env its interval; the other's is chosen
    plans = plan_evaluations(["A=100"], None, ["A", "B"], {"A": 3000, "B": 3000}, {"A": 200, "B": 200})
    assert plans["A"].eval_freq == 100 and plans["B"].eval_freq == 1500


def test_a_chosen_interval_is_a_multiple_of_the_runs_n_envs():
    n_envs = {ENV: {"ppo": 4, "meso": 1}}
    plan = plan_evaluations(None, None, [ENV], {ENV: 6000}, {ENV: 200}, n_envs)[ENV]
    assert plan.eval_freq % 4 == 0 and plan.share <= MAX_EVAL_SHARE
    assert evaluation_warnings({ENV: plan}, n_envs) == []
    given = plan_evaluations(["150"], 1, [ENV], {ENV: 6000}, {ENV: 200}, n_envs)
    assert any("not a multiple of n_envs 4 of ppo" in warning for warning in evaluation_warnings(given, n_envs))


def test_plan_grid_gives_every_run_of_an_env_the_same_schedule():
    plan = plan_grid(grid(3000, SHORT_GRID_FIXES[1:]), [ENV])
    assert plan.refusals == [] and plan.warnings == []
    assert {(spec.eval_freq, spec.n_eval_episodes) for spec in plan.specs} == {(1500, 1)}
    assert len(plan.specs) == 8


def test_the_help_states_the_rule():
    text = " ".join(compare.make_parser().format_help().split())
    assert "25% of the training steps" in text and "step limit" in text and "--allow-untrained" in text


# --- a finished grid asked for other settings ---------------------------------------------------------------


def test_differences_are_said_in_words():
    have, ask = "the finished runs have", "this grid asks for"
    recorded = {"n_timesteps": "3000", "spec.n_timesteps": "3000", "eval_freq": "150"}
    assert (
        _differences(recorded, {**recorded, "n_timesteps": "4000", "spec.n_timesteps": "4000"}, have, ask)
        == "the finished runs have n_timesteps 3000, this grid asks for 4000"
    )
    both = _differences(recorded, {"n_timesteps": "4000", "spec.n_timesteps": "4000", "eval_freq": "200"}, have, ask)
    assert (
        both
        == "the finished runs have eval_freq 150 and n_timesteps 3000; this grid asks for eval_freq 200 and n_timesteps 4000"
    )
    versions = _differences({"versions.torch": '"2.9.0"'}, {"versions.torch": '"2.13.0"'}, have, ask)
    assert versions == "the finished runs have torch 2.9.0, this grid asks for 2.13.0"
    assert _differences(recorded, recorded, have, ask) == ""


@pytest.mark.timeout(300)
def test_a_finished_grid_asked_for_a_larger_budget_is_refused_in_words(tmp_path, capsys):
    results = tmp_path / "results"
    # MeSO that only steps the env (no gradient step before learning_starts): a run of seconds
    argv = ["--algos", "meso", "--envs", ENV, "--seeds", "0", "--hyperparams", "meso:learning_starts=1000000"]
    argv += ["--allow-untrained", "--eval-freq", "100", "--n-eval-episodes", "1", "--no-save-models", "--n-workers", "1"]
    argv += ["--results-dir", str(results)]
    assert exit_code([*argv, "--n-timesteps", "200"]) == 0
    before = (results / ENV / "meso" / "seed_0" / RUN_FILE).read_text()
    capsys.readouterr()
    assert exit_code([*argv, "--n-timesteps", "400"]) == 2
    out = " ".join(capsys.readouterr().out.split())
    # (with the training code edited between the two commands, its digest is a second difference, said alike)
    assert re.search(
        r"meso/Pendulum-v1 \(seed_0\): the finished runs have n_timesteps 200(, | and .*; )"
        r"this grid asks for (n_timesteps )?400",
        out,
    )
    assert "a new results folder (--results-dir)" in out and "(--variant NAME=ALGO:KEY=VALUE)" in out
    assert "{" not in out and "recorded" not in out
    assert (results / ENV / "meso" / "seed_0" / RUN_FILE).read_text() == before
    assert json.loads(before)["n_timesteps"] == 200


# --- the documented commands ------------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parent.parent


def documented_compares(document: str, heading: str) -> list[list[str]]:
    """The ``sb3-meso compare`` commands of the first bash block under ``heading`` in ``document``, as argv lists."""
    section = (ROOT / document).read_text().split(heading, 1)[1]
    block = section.split("```bash\n", 1)[1].split("```", 1)[0]
    commands = [shlex.split(line, comments=True) for line in block.replace("\\\n", " ").splitlines()]
    return [command[2:] for command in commands if command[:2] == ["sb3-meso", "compare"]]


def with_results_dir(argv: list[str], results: Path) -> list[str]:
    argv = list(argv)
    argv[argv.index("--results-dir") + 1] = str(results)
    return argv


@pytest.mark.timeout(300)
def test_the_reproduce_command_of_the_docs_runs_as_written(tmp_path, capsys, no_runs):
    commands = documented_compares("docs/benchmarks.md", "## Reproducing the committed results")
    assert len(commands) == 2
    for argv in commands:
        assert exit_code(with_results_dir(argv, tmp_path / "results")) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    # the grid's evaluation costs more than training, as it did when it was run, and nothing else is unusual
    warnings = [line for line in out.splitlines() if line.startswith("warning")]
    assert len(warnings) == 6 and all(" costs " in line and "above 25%" in line for line in warnings)
    # 5 seeds of meso and sac, 3 of td3 and ppo, on 3 envs; PPO to the steps its whole rollouts reach
    assert len(no_runs) == 48
    budgets = {(spec.algo, spec.env_id): spec.n_timesteps for spec in no_runs}
    assert budgets["ppo", "Pendulum-v1"] == 8192 and budgets["ppo", "InvertedPendulum-v5"] == 6144
    assert budgets["sac", "Hopper-v5"] == 8000 and {spec.eval_freq for spec in no_runs} == {500}


@pytest.mark.timeout(300)
def test_the_readmes_comparison_runs_in_under_an_hour(tmp_path, capsys, no_runs):
    (argv,) = documented_compares("README.md", "## Comparing against SAC, TD3 and PPO")
    assert exit_code(with_results_dir(argv, tmp_path / "results")) == 0
    out = capsys.readouterr().out
    assert "warning" not in out and len(no_runs) == 12 and {spec.n_timesteps for spec in no_runs} == {8192}
    # the estimate the README quotes
    assert "estimated compute: 12 runs, 98,304 env steps (and at most 24,000 evaluating), 73,968 gradient steps" in out
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "12 runs, 98,304 env steps, 73,968 gradient steps" in readme
