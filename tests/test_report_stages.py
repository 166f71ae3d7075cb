"""``sb3-meso report --at`` and ``--threshold``: runs read at a stage of their schedule, against hand-computed values."""

import dataclasses
import json
import math
import re

import pandas as pd
import pytest
from conftest import hand_made_run, write_run_folder

from sb3_meso.experiments import report
from sb3_meso.experiments.report.claims import CLAIMS, seed_measures, steps_to_threshold
from sb3_meso.experiments.report.data import read_report_data
from sb3_meso.experiments.report.runs import load_runs, stage_text
from sb3_meso.experiments.store import RUN_FILE

ENV = "Hopper-v5"
BUDGET = 1000


@pytest.fixture(autouse=True)
def few_reps(monkeypatch):
    # The aggregate rows' bootstrap is not what these tests check: fewer replications keep them fast
    monkeypatch.setattr(report.aggregate, "AGGREGATE_REPS", 100)


def write_paused_run(root, algo: str, seed: int, returns: list[float], status: str = "paused", **recorded):
    """
    A run of ``BUDGET`` steps with one evaluation every 100 steps (``returns``), paused at its last one; ``recorded``:
    more ``run.json`` keys.
    """
    reached = 100 * (len(returns) - 1)
    info = {"algo": algo, "env_id": ENV, "seed": seed, "status": status, "wall_time_s": 1.0, "n_timesteps": BUDGET}
    info.update(recorded)
    info.update(eval_freq=100, gradient_steps=reached, trained_steps=reached)
    if status == "paused":
        info["paused_at"] = reached
    rows = [
        {"mean_return": r, "action_smoothness": 0.1, "ctrl_reward": -1.0, "policy_std": 0.3, "q_min_mean": float(i)}
        for i, r in enumerate(returns)
    ]
    return write_run_folder(root, info, rows, {"timesteps": reached, "step": [1, 2], "d_0": [0.1, 0.2]})


@pytest.fixture
def staged_grid(tmp_path):
    """meso paused at step 400, sac at step 600, five seeds each, of 1000-step runs."""
    root = tmp_path / "results"
    for seed in range(5):
        write_paused_run(root, "meso", seed, [0, 10, 20, 30 + seed, 40 + seed])
        write_paused_run(root, "sac", seed, [0, 5, 10, 15, 20, 25 + seed, 30 + seed])
    return root


def table_row(markdown: str, algo: str) -> list[str]:
    section = markdown.split(f"## {ENV}\n", 1)[1].split("\n## ", 1)[0]
    (row,) = [line for line in section.splitlines() if line.startswith(f"| {algo} |")]
    return [cell.strip() for cell in row.strip("|").split("|")]


def claim_cell(markdown: str, claim: str) -> list[str]:
    section = markdown.split("### meso vs sac")[1].split("###")[0]
    (row,) = [line for line in section.splitlines() if line.startswith(f"| {ENV}") and f"| {claim} |" in line]
    return [cell.strip() for cell in row.strip("|").split("|")]


def test_at_a_stage_every_run_is_read_at_that_step(staged_grid, tmp_path):
    report.main([str(staged_grid), "--output-dir", str(tmp_path), "--at", "400", "--strict"])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    assert "0 finished run(s), 10 paused, 0 failed, 0 incomplete or damaged" in markdown
    assert "**Read at 400 of 1000 steps (40% of each run's schedule)**" in markdown
    # The final return at step 400: meso 40..44 (mean 42), sac 20 for every seed
    assert table_row(markdown, "meso")[1:4] == ["5", "400", "42.0"]
    assert table_row(markdown, "sac")[1:4] == ["5", "400", "20.0"]
    task, _, _, verdict, *_ = claim_cell(markdown, CLAIMS[0].text)
    assert task == f"{ENV} (at 400 of 1000 steps (40% of each run's schedule))" and verdict == "**holds**"
    summary = pd.read_csv(tmp_path / report.SUMMARY_FILE)
    assert summary["timesteps"].tolist() == [400, 400]


def test_by_default_each_cell_is_read_at_the_step_all_its_runs_reached(staged_grid, tmp_path):
    write_paused_run(staged_grid, "sac", 5, [0, 5, 10, 15, 20, 25])  # paused at 500: the sac cell is read there
    report.main([str(staged_grid), "--output-dir", str(tmp_path)])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    assert "**Read at 400 of 1000, 500 of 1000 steps of the runs' schedules**" in markdown
    # sac at step 500: seeds 0-4 return 25 + seed, seed 5 returns 25: (25 + 26 + 27 + 28 + 29 + 25) / 6 = 26.67
    assert table_row(markdown, "sac")[1:4] == ["6", "500", "26.7"]
    assert table_row(markdown, "meso")[1:4] == ["5", "400", "42.0"]


def test_runs_short_of_the_stage_are_left_out_and_listed(staged_grid, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(staged_grid), "--output-dir", str(tmp_path), "--at", "500", "--strict"])
    assert exit_info.value.code == 1
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    assert "0 finished run(s), 5 paused, 0 failed, 5 incomplete or damaged" in markdown
    assert "`results/Hopper-v5/meso/seed_0`: paused at step 400, before the stage 500 (--at)" in markdown
    assert "No claims table for `meso` vs `sac`: no finished runs of `meso`." in markdown


def test_a_finished_run_is_read_at_an_earlier_stage(tmp_path):
    root = tmp_path / "results"
    returns = [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100]  # evaluations at 0..1000: the whole budget
    for seed in range(5):
        write_paused_run(root, "meso", seed, returns, status="ok")
    runs, _, left_out = load_runs(root, at=300)
    assert not left_out and {r.stage for r in runs} == {300}
    assert [r.evaluations["mean_return"].iloc[-1] for r in runs] == [30] * 5
    # Its action differences are of step 1000, after the stage: not shown as the stage's
    assert all(r.action_diffs is None for r in runs)
    runs, _, _ = load_runs(root)
    assert stage_text(runs) == "" and all(r.action_diffs is not None for r in runs)


def test_steps_to_a_threshold_by_hand():
    run = hand_made_run(pd.DataFrame({"timesteps": [0, 100, 200, 300], "mean_return": [1, 5, 3, 7]}), eval_freq=100)
    assert steps_to_threshold(run, 5.0) == (100.0, False)
    assert steps_to_threshold(run, 6.0) == (300.0, False)
    # Never reached by step 300: censored at the next evaluation, 400
    assert steps_to_threshold(run, 8.0) == (400.0, True)
    measured = run.evaluations.assign(**dict.fromkeys(["action_smoothness", "ctrl_reward", "policy_std", "q_min_mean"], 0.0))
    measures = seed_measures(dataclasses.replace(run, evaluations=measured), [5.0, 8.0])
    assert (measures["steps_to_5"], measures["steps_to_8"]) == (100.0, 400.0)


def test_a_threshold_claim_with_censored_runs(staged_grid, tmp_path):
    report.main([str(staged_grid), "--output-dir", str(tmp_path), "--at", "400", "--threshold", f"{ENV}=30", f"{ENV}=2500"])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    # meso reaches 30 at step 300 (30 + seed); sac's returns by step 400 stay at 20 or below: censored at 500
    _, _, _, verdict, _, numbers, _, _ = claim_cell(markdown, "steps to a return of 30 fewer")
    assert verdict == "**holds**"
    assert numbers.startswith("300 [300, 300] vs 500 [500, 500] (5 vs 5 seeds)")
    assert numbers.endswith("not reached by 0 of 5 vs 5 of 5 seeds (counted at their next evaluation)")
    # Neither reaches 2500: both censored at 500, the same values
    _, _, _, verdict, _, numbers, _, _ = claim_cell(markdown, "steps to a return of 2500 fewer")
    assert verdict == "**inconclusive**" and "not reached by 5 of 5 vs 5 of 5 seeds" in numbers
    # Both threshold cells are in Holm's family with the five other claims measured here (Q spikiness needs
    # evaluations after the warm-up)
    assert "**7 cells are in Holm's family.**" in markdown


def test_a_censored_run_ranks_after_one_that_reached_the_threshold_at_its_last_evaluation():
    frame = pd.DataFrame({"timesteps": [0, 100, 200], "mean_return": [0, 1, 9]})
    reached_last = steps_to_threshold(hand_made_run(frame, eval_freq=100), 9.0)
    never = steps_to_threshold(hand_made_run(frame, eval_freq=100), 10.0)
    assert reached_last == (200.0, False) and never == (300.0, True) and never[0] > reached_last[0]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--threshold", "Hopper-v5"], "is not ENV=RETURN"),
        (["--threshold", "Hopper-v5=high"], "is not ENV=RETURN"),
        (["--at", "-1"], "--at must be a step >= 0"),
    ],
)
def test_bad_stage_arguments_are_refused(staged_grid, capsys, args, message):
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(staged_grid), *args])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_a_threshold_on_a_task_without_runs_is_refused(staged_grid, tmp_path):
    with pytest.raises(SystemExit, match="--threshold names Humanoid-v5, which has no usable runs"):
        report.main([str(staged_grid), "--output-dir", str(tmp_path), "--threshold", "Humanoid-v5=5000"])
    assert not (tmp_path / report.REPORT_FILE).exists()


def test_steps_to_threshold_is_nan_free():
    frame = pd.DataFrame({"timesteps": [0], "mean_return": [0.0]})
    step, censored = steps_to_threshold(hand_made_run(frame), 1.0)
    assert censored and not math.isnan(step)


def test_at_a_glance_says_a_stage_is_of_a_longer_schedule(staged_grid, tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "at_a_glance", Path(__file__).parent.parent / "benchmarks" / "at_a_glance.py"
    )
    at_a_glance = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(at_a_glance)
    report.main([str(staged_grid), "--output-dir", str(tmp_path), "--at", "400"])
    assert at_a_glance.budget(read_report_data(tmp_path)) == ("0.04% (0.4k steps) of a 1k-step schedule", 1)


def test_a_staged_run_s_wall_time_is_the_sum_of_its_stages_and_the_machines_are_named(tmp_path):
    root = tmp_path / "results"
    for seed in range(2):
        run = write_paused_run(root, "meso", seed, [0, 10, 20])
        info = json.loads((run / RUN_FILE).read_text())
        info["stages"] = [
            {"from_step": 0, "reached": 100, "wall_time_s": 30.0 + seed, "cpu": "AMD EPYC"},
            {"from_step": 100, "reached": 200, "wall_time_s": 50.0, "cpu": "Intel Xeon"},
        ]
        (run / RUN_FILE).write_text(json.dumps(info))
    report.main([str(root), "--output-dir", str(tmp_path), "--claims", "meso:sac"])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    # (30 + 50 + 31 + 50) / 2 = 80.5 s a run, not run.json's 1 s of the last attempt
    assert pd.read_csv(tmp_path / report.SUMMARY_FILE)["wall_time_s"].tolist() == [80.5]
    assert "Machines (each run's stages, from `run.json`): AMD EPYC (2 stages); Intel Xeon (2 stages)." in markdown


# --- the analysis plan (plan.yml) -----------------------------------------------------------------------------

PLAN = """\
fixed_at: "2026-12-01T00:00:00+00:00"
pairs: ["meso:sac"]
claims: [final_return, steps_to_30]
thresholds: {Hopper-v5: [30]}
tests: [welch, permutation]
multiplicity: holm
alpha: 0.05
"""


def planned_grid(root, started_at: str):
    for seed in range(5):
        write_paused_run(root, "meso", seed, [0, 10, 20, 30 + seed, 40 + seed], started_at=started_at)
        write_paused_run(root, "sac", seed, [0, 5, 10, 15, 20 + seed], started_at=started_at)
    (root / "plan.yml").write_text(PLAN)
    return root


def test_a_plan_fixed_before_the_runs_names_the_cells_holm_covers(tmp_path):
    results = planned_grid(tmp_path / "results", started_at="2026-12-02T10:00:00+00:00")
    # No --claims and no --threshold: the plan's pair and threshold are the report's
    report.main([str(results), "--output-dir", str(tmp_path)])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    assert "**Analysis plan**: `plan.yml`, fixed at 2026-12-01T00:00:00+00:00" in markdown
    assert "**2 cells are in Holm's family.**" in markdown
    claims = pd.read_csv(tmp_path / report.CLAIMS_FILE)
    per_task = claims[~claims["task"].str.startswith("across")].set_index("measure")
    assert per_task.loc["final_return", "plan"] == "planned" and per_task.loc["steps_to_30", "plan"] == "planned"
    assert (per_task.drop(["final_return", "steps_to_30"])["plan"] == "exploratory").all()
    # meso 40..44 vs sac 20..24: both tests separate, and the Welch p survives Holm over the 2 planned cells
    assert per_task.loc["final_return", "verdict"] == "holds" and per_task.loc["final_return", "holm"] == "holds"
    assert per_task.loc["final_return", "permutation_p"] == pytest.approx(2 / 252)
    # an exploratory cell gets its plain verdict and no Holm verdict
    assert per_task.loc["action_smoothness", "holm"] == "-"
    # A claim the command line adds is exploratory too: the plan's cells stay the family
    report.main([str(results), "--output-dir", str(tmp_path), "--claims", "meso:sac", "sac:meso"])
    claims = pd.read_csv(tmp_path / report.CLAIMS_FILE)
    assert set(claims.loc[claims["algo"] == "sac", "plan"]) == {"exploratory", "outside the family"}
    assert "**2 cells are in Holm's family.**" in (tmp_path / report.REPORT_FILE).read_text()


def test_a_plan_fixed_after_the_first_run_started_is_not_followed(tmp_path):
    results = planned_grid(tmp_path / "results", started_at="2026-11-30T10:00:00+00:00")
    report.main([str(results), "--output-dir", str(tmp_path)])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    assert (
        "**No analysis plan** (plan.yml was fixed at 2026-12-01T00:00:00+00:00, after the first run started "
        "(2026-11-30T10:00:00+00:00)): every verdict below is **exploratory**"
    ) in markdown
    claims = pd.read_csv(tmp_path / report.CLAIMS_FILE)
    assert "planned" not in set(claims["plan"])


def test_a_plan_is_not_followed_when_a_run_records_no_start(tmp_path):
    results = planned_grid(tmp_path / "results", started_at="2026-12-02T10:00:00+00:00")
    write_paused_run(results, "meso", 9, [0, 10, 20, 30, 40])  # no started_at
    report.main([str(results), "--output-dir", str(tmp_path)])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    assert "**No analysis plan** (plan.yml cannot be checked against the runs: not every run.json" in markdown
    assert "planned" not in set(pd.read_csv(tmp_path / report.CLAIMS_FILE)["plan"])


@pytest.mark.parametrize(
    "change, message",
    [
        (("tests: [welch, permutation]", "tests: [mann-whitney]"), "sb3-meso report runs ['welch', 'permutation']"),
        (("multiplicity: holm", "multiplicity: bonferroni"), "corrects with 'holm'"),
        (("alpha: 0.05", "alpha: 0.01"), "tests at 0.05"),
        (("steps_to_30]", "steps_to_40]"), "claim(s) steps_to_40 unknown"),
        (("+00:00", ""), "has no time zone"),
        (("alpha: 0.05", "alpha: 0.05\nseeds: 5"), "unknown key(s) seeds"),
        (('pairs: ["meso:sac"]', "pairs: [meso]"), "pair 'meso' is not ALGO:BASELINE"),
    ],
)
def test_a_plan_the_report_cannot_follow_is_refused(tmp_path, change, message):
    results = planned_grid(tmp_path / "results", started_at="2026-12-02T10:00:00+00:00")
    plan = results / "plan.yml"
    plan.write_text(plan.read_text().replace(*change))
    with pytest.raises(SystemExit, match=re.escape(message)):
        report.main([str(results), "--output-dir", str(tmp_path)])
    assert not (tmp_path / report.REPORT_FILE).exists()
