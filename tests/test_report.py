"""``sb3-meso report``: the Markdown table's numbers equal numbers recomputed from the raw files; every figure exists."""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import ALGOS, ENV, SEEDS, tiny_grid, write_run_folder
from scipy import stats

from sb3_meso.callbacks import EVALUATIONS_FILE
from sb3_meso.experiments import report
from sb3_meso.experiments.report import figures as figures_module
from sb3_meso.experiments.report.claims import CLAIMS, claim_verdict
from sb3_meso.experiments.report.figures import FIGURE_FILES, FIGURES_DIR, heatmap_file, plot_over_training
from sb3_meso.experiments.report.markdown import wall_time_text
from sb3_meso.experiments.report.runs import load_runs, resumed_wall_time, wall_time
from sb3_meso.experiments.report.stats import iqm, t_interval

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


RETURN_CLAIM = CLAIMS[0].text


def _table_rows(markdown: str, env: str) -> dict[str, list[str]]:
    """The cells of the table under ``## env``, by algorithm."""
    section = markdown.split(f"## {env}\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and not line.startswith("| algorithm")]
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows if "---" not in row]
    return {c[0]: c[1:] for c in cells}


def _ci(values):
    """Student's t-interval of the mean, by hand."""
    x = np.asarray(values, dtype=float)
    half = stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x))
    return f"[{x.mean() - half:.1f}, {x.mean() + half:.1f}]"


def _assert_figures(output: Path, envs):
    names = [*FIGURE_FILES.values(), *(heatmap_file(env) for env in envs)]
    for name in names:
        data = (output / FIGURES_DIR / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5_000, name
        assert f"({FIGURES_DIR}/{name})" in (output / report.REPORT_FILE).read_text()


def test_report_on_tiny_grid(tmp_path_factory, tmp_path):
    results = tiny_grid(tmp_path_factory)["dir"]
    report.main([str(results), "--output-dir", str(tmp_path)])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    _assert_figures(tmp_path, [ENV])
    rows = _table_rows(markdown, ENV)
    assert sorted(rows) == sorted(ALGOS)
    for algo in ALGOS:
        runs = [results / ENV / algo / f"seed_{seed}" for seed in SEEDS]
        evaluations = [pd.read_csv(run / EVALUATIONS_FILE) for run in runs]
        finals = [e.iloc[-1] for e in evaluations]
        infos = [json.loads((run / "run.json").read_text()) for run in runs]
        # The final window: the evaluations of the last 10% of the budget
        budget = infos[0]["n_timesteps"]
        returns = [e.loc[e["timesteps"] >= budget - round(0.1 * budget), "mean_return"].mean() for e in evaluations]
        n_seeds, steps, mean, ci, iqm, last, smooth, ctrl, ctrl_max, per_step, wall, trained, gradient = rows[algo]
        assert int(n_seeds) == len(SEEDS)
        assert int(steps) == int(finals[0]["timesteps"])
        assert mean == f"{np.mean(returns):.1f}"
        assert last == f"{np.mean([f['mean_return'] for f in finals]):.1f}"
        # 2 seeds < MIN_SEEDS_FOR_CI: the range, labelled as one, not an interval
        assert ci == f"range [{min(returns):.1f}, {max(returns):.1f}]"
        assert iqm == "n/a"  # 2 seeds < IQM_MIN_SEEDS
        assert smooth == f"{np.mean([f['action_smoothness'] for f in finals]):.4f}"
        assert ctrl == ctrl_max == per_step == "n/a"  # Pendulum reports no reward_ctrl
        # a run's wall time is the sum over its recorded stages (a few ms apart from run.json's own wall_time_s)
        walls = [sum(stage["wall_time_s"] for stage in info["stages"]) for info in infos]
        assert wall == f"{np.mean(walls):.0f}"
        # what the runner recorded: the seeds of a cell train the same steps
        assert trained == str(infos[0]["trained_steps"]) and gradient == str(infos[0]["gradient_steps"])
        assert {info["trained_steps"] for info in infos} == {infos[0]["trained_steps"]} and infos[0]["gradient_steps"] > 0
    summary = pd.read_csv(tmp_path / report.SUMMARY_FILE)
    assert sorted(summary["algo"]) == sorted(ALGOS)


def _write_run(root: Path, env: str, algo: str, seed: int, returns, smoothness, ctrl, wall, status="ok"):
    # The budget: the last evaluation's step (a finished run records it; without it a run cannot be verified)
    n_timesteps = 100 * max(len(returns) - 1, 1)
    info = {"algo": algo, "env_id": env, "seed": seed, "status": status, "wall_time_s": wall, "n_timesteps": n_timesteps}
    if status != "ok":
        write_run_folder(root, {**info, "error": "RuntimeError: boom"}, [])
        return
    rows = [
        {
            "mean_return": ret,
            "mean_ep_length": 10.0 * (i + 1),
            "action_smoothness": smoothness[i],
            "ctrl_reward": ctrl[i],
            "policy_std": 0.5 - 0.1 * i if algo != "td3" else math.nan,
            "q_min_mean": float(i + seed),
        }
        for i, ret in enumerate(returns)
    ]
    action_diffs = {"timesteps": 200, "step": [1, 2, 3], "d_0": [0.1, 0.2, 0.3], "d_1": [0.0, 0.5, 1.0]}
    write_run_folder(root, info, rows, action_diffs)


def test_report_numbers_on_hand_made_results(tmp_path):
    # meso: 5 seeds with final returns 1, 2, 3, 4, 100 -> mean 22.0, IQM (mean of 2, 3, 4) = 3.0
    finals = [1.0, 2.0, 3.0, 4.0, 100.0]
    for seed, final in enumerate(finals):
        _write_run(
            tmp_path,
            "Hopper-v5",
            "meso",
            seed,
            [0.0, 0.5, final],
            [0.3, 0.2, 0.1 * (seed + 1)],
            [-5, -4, -2.0 - seed],
            wall=10.0 * (seed + 1),
        )
    # td3: 3 seeds, final 10, 20, 60 -> mean 30.0, no IQM; smoothness 0.2, ctrl -1 / -2 / -3 -> -2.00
    for seed, final in enumerate([10.0, 20.0, 60.0]):
        _write_run(tmp_path, "Hopper-v5", "td3", seed, [0.0, 1.0, final], [0.5, 0.4, 0.2], [-9, -9, -1.0 - seed], wall=7.0)
    _write_run(tmp_path, "Hopper-v5", "td3", 3, [], [], [], wall=1.0, status="error")

    report.write_report(tmp_path)
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    _assert_figures(tmp_path, ["Hopper-v5"])
    rows = _table_rows(markdown, "Hopper-v5")
    assert list(rows) == ["meso", "td3"]
    # meso: smoothness mean(0.1 .. 0.5) = 0.3; ctrl mean(-2 .. -6) = -4.0, Table II's max -2.0, per step (episodes
    # of 30 steps at the last evaluation) -4/30; wall mean(10 .. 50) = 30; these run.json files record no trained
    # steps (as the committed grids'). The final window of a 200-step budget holds the last evaluation only.
    assert rows["meso"] == [
        "5",
        "200",
        "22.0",
        _ci(finals),
        "3.0",
        "22.0",
        "0.3000",
        "-4.0000",
        "-2.0000",
        f"{-4 / 30:.5f}",
        "30",
        "not recorded",
        "not recorded",
    ]
    # td3: 3 seeds, below MIN_SEEDS_FOR_CI: its range, not a CI
    assert rows["td3"] == [
        "3",
        "200",
        "30.0",
        "range [10.0, 60.0]",
        "n/a",
        "30.0",
        "0.2000",
        "-2.0000",
        "-1.0000",
        f"{-2 / 30:.5f}",
        "7",
        "not recorded",
        "not recorded",
    ]
    lo, hi = (float(x) for x in rows["meso"][3].strip("[]").split(","))
    assert lo < 22.0 < hi  # a t-interval, unlike a percentile bootstrap, may reach past the values
    assert "`td3/Hopper-v5/3`: RuntimeError: boom" in markdown
    assert "8 finished run(s), 1 failed" in markdown


def test_curves_with_few_points_have_markers(tmp_path_factory, monkeypatch):
    runs, _, _ = load_runs(tiny_grid(tmp_path_factory)["dir"])
    drawn = []
    monkeypatch.setattr(figures_module, "save_figure", lambda fig, path: drawn.append(fig))
    plot_over_training(runs, "mean_return", "return", "title", tmp_path_factory.mktemp("fig") / "curves.png")
    (figure,) = drawn
    lines = figure.axes[0].get_lines()
    assert lines and all(line.get_marker() == "o" for line in lines)


def test_interval_and_iqm_edge_cases():
    assert t_interval([2.0, 2.0, 2.0]) == (2.0, 2.0)
    assert all(math.isnan(v) for v in t_interval([1.0]))
    assert iqm([5.0, 1.0, 100.0, 3.0, 2.0]) == pytest.approx(10.0 / 3.0)  # middle three: 2, 3, 5
    assert math.isnan(iqm([1.0, 2.0, 3.0, 4.0]))


def test_claims_table_verdicts(tmp_path, monkeypatch):
    # The aggregate rows' bootstrap is not what this test checks: fewer replications keep it fast
    monkeypatch.setattr(report.aggregate, "AGGREGATE_REPS", 100)
    # meso: 5 seeds with higher return and std, lower smoothness; sac: 5 seeds. ppo: 2 seeds (too few).
    for seed in range(5):
        _write_run(
            tmp_path, "Hopper-v5", "meso", seed, [0.0, 50.0, 100.0 + seed], [0.3, 0.2, 0.10 + 0.001 * seed], [-3, -2, -1.0], 1
        )
        _write_run(
            tmp_path,
            "Hopper-v5",
            "sac",
            seed,
            [0.0, 40.0, 50.0 + seed],
            [0.3, 0.2, 0.20 + 0.001 * seed],
            [-3, -2, -1.0 - 0.1 * seed],
            1,
        )
    for seed in range(2):
        _write_run(tmp_path, "Hopper-v5", "ppo", seed, [0.0, 10.0, 20.0 + seed], [0.3, 0.2, 0.1], [-3, -2, -1.0], 1)
    report.write_report(tmp_path, claims=[("meso", "sac"), ("meso", "ppo"), ("meso", "td3")])
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    section = markdown.split("### meso vs sac")[1].split("###")[0]
    verdicts = {
        row.split("|")[2].strip(): row.split("|")[4].strip() for row in section.splitlines() if row.startswith("| Hopper")
    }
    assert verdicts[RETURN_CLAIM] == "**holds**"
    assert verdicts["consecutive actions smoother (Fig. 5: lower mean abs(a_t - a_(t-1)))"] == "**holds**"
    # the same std in both (the helper writes 0.5 - 0.1 i): no difference
    assert verdicts["policy std above the baseline's (Fig. 6)"] == "**inconclusive**"
    # sac's control reward -1.0 .. -1.4 against meso's -1.0 everywhere: Welch p 0.047, the exact permutation test's
    # 12/252 = 0.048 (sac's seed 0 ties meso's values): both just below 0.05
    assert verdicts["control cost lower (Table II: episode sum of `reward_ctrl` closer to 0)"] == "**holds**"
    ppo = markdown.split("### meso vs ppo")[1].split("##")[0]
    assert "too few seeds for a verdict" in ppo and "(5 vs 2 seeds); a verdict needs 5 seeds a side" in ppo
    # Evaluations at steps 0, 100 and 200, learning_starts 0: the two after it are the warm-up, none is left
    q_row = next(row for row in section.splitlines() if "Q estimates less spiky" in row)
    assert "| **n/a** |" in q_row
    for algo in ("meso", "sac"):
        assert (
            f"not measured for {algo}: Q spikiness needs 3 evaluations with a Qmin after the warm-up (after "
            "learning_starts, less the first 2), and these runs have 0; more frequent evaluations measure it"
        ) in q_row
    # ppo's 2 seeds show their range, not a CI: final returns 20 and 21
    assert "vs 20.5 range [20, 21] (5 vs 2 seeds)" in ppo
    assert "### meso vs td3" not in markdown, "a pair without runs has no table"
    assert "No claims table for `meso` vs `td3`: no finished runs of `td3`." in markdown


def test_claim_verdict_directions():
    low, high = [1.0, 1.1, 1.2, 1.05, 1.15], [2.0, 2.1, 2.2, 2.05, 2.15]
    assert claim_verdict(high, low, higher=True)[0] == "holds"
    assert claim_verdict(low, high, higher=True)[0] == "contradicted"
    assert claim_verdict(low, high, higher=False)[0] == "holds"
    assert claim_verdict(low, low, higher=True)[0] == "inconclusive"
    assert claim_verdict(low[:4], high, higher=True)[0] == "too few seeds for a verdict"
    assert claim_verdict([math.nan] * 5, high, higher=True)[0] == "n/a"


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_a_run_with_an_infinite_or_missing_return_is_listed_as_damaged(tmp_path, bad):
    for seed in range(2):
        final = bad if seed == 1 else 3.0
        _write_run(tmp_path, "Hopper-v5", "meso", seed, [0.0, 1.0, final], [0.3, 0.2, 0.1], [-1, -1, -1.0], wall=1.0)
    report.write_report(tmp_path)
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    damaged = markdown.split("## Incomplete or damaged runs", 1)[1]
    assert "seed_1" in damaged and ("mean_return infinite" in damaged or "mean_return missing (NaN)" in damaged)
    assert "1 finished run(s)" in markdown


def test_wall_time_is_every_attempt_s_and_the_resumed_part_is_shown(tmp_path):
    """A run stopped at step 250 and resumed from its checkpoint at 200: three attempts, two of them resumed."""
    stages = [
        {"from_step": 0, "reached": 250, "wall_time_s": 30.0, "stopped": True},
        {"from_step": 200, "reached": 400, "wall_time_s": 20.0},
        {"from_step": 400, "reached": 600, "wall_time_s": 15.0},
    ]
    info = {"wall_time_s": 15.0, "stages": stages, "resumed": [{"from_step": 200}, {"from_step": 400}]}
    assert wall_time(info) == 65.0 and resumed_wall_time(info) == 35.0
    # A run that records a resume but no stages: its wall time is its last attempt's, and says so
    assert wall_time({"wall_time_s": 15.0, "resumed": [{}]}) == 15.0
    assert math.isnan(resumed_wall_time({"wall_time_s": 15.0, "resumed": [{}]}))
    assert resumed_wall_time({"wall_time_s": 15.0}) == 0.0
    assert [wall_time_text(65.0, 35.0), wall_time_text(15.0, math.nan), wall_time_text(9.0, 0.0)] == [
        "65 (35 resumed)",
        "15 (last attempts only)",
        "9",
    ]
    # In the report's table: the mean over seeds of both
    for seed, wall in enumerate((65.0, 45.0)):
        write_run_folder(
            tmp_path,
            {
                "algo": "meso",
                "env_id": "Hopper-v5",
                "seed": seed,
                "status": "ok",
                "wall_time_s": 15.0,
                "n_timesteps": 100,
                "stages": [{"from_step": 0, "wall_time_s": wall - 35.0}, *stages[1:]],
            },
            [{"mean_return": 1.0, "q_min_mean": 1.0}, {"mean_return": 2.0, "q_min_mean": 1.0}],
        )
    report.write_report(tmp_path, claims=[])
    assert _table_rows((tmp_path / report.REPORT_FILE).read_text(), "Hopper-v5")["meso"][10] == "55 (35 resumed)"
