"""
The statistics across tasks of ``sb3-meso report`` (rliable) and the claims section's honesty rules, against hand
computations on small made-up grids: probability of improvement, IQM of normalised return, the verdict at its edges,
Holm's correction, ranges below 5 seeds, runs that did not train.
"""

import importlib.util
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import hand_made_run, write_run_folder

from sb3_meso.experiments import report
from sb3_meso.experiments.reference_scores import ReferenceScore
from sb3_meso.experiments.report import aggregate
from sb3_meso.experiments.report import figures as figures_module
from sb3_meso.experiments.report.claims import CLAIMS, claim_rows, comparisons
from sb3_meso.experiments.report.data import REPORT_DATA_FILE, ReportDataError, across_tasks, read_report_data
from sb3_meso.experiments.report.figures import FIGURE_FILES, FIGURES_DIR, band_note, policy_families
from sb3_meso.experiments.report.runs import load_runs
from sb3_meso.experiments.report.summary import steps_text

RETURN_CLAIM = CLAIMS[0].text


def _write_run(root: Path, env: str, algo: str, seed: int, returns, **recorded) -> None:
    """A finished run whose evaluations at steps 0, 100, ... have ``returns``; ``recorded``: extra run.json keys."""
    info = {"algo": algo, "env_id": env, "seed": seed, "status": "ok", "wall_time_s": 1.0}
    info["n_timesteps"] = 100 * (len(returns) - 1)
    rows = [
        {
            "mean_return": ret,
            "action_smoothness": 0.1 + 0.01 * seed,
            "ctrl_reward": math.nan,
            "policy_std": 0.5,
            "q_min_mean": 10.0 * i + seed,
        }
        for i, ret in enumerate(returns)
    ]
    write_run_folder(root, {**info, **recorded}, rows, {"timesteps": 100, "step": [1, 2], "d_0": [0.1, 0.2]})


@pytest.fixture
def few_reps(monkeypatch):
    """
    Fewer bootstrap replications, for tests that check point estimates and rules, not a CI's digits; and reference
    scores for the made-up tasks (0 and 1 of their normalisation).
    """
    monkeypatch.setattr(aggregate, "AGGREGATE_REPS", 200)
    for task, zero, one in (("T1", 0.0, 30.0), ("T2", -100.0, -70.0), ("T", 0.0, 30.5)):
        monkeypatch.setitem(aggregate.REFERENCE_SCORES, task, ReferenceScore(zero, 10, one, f"made up for {task}"))


def _section(markdown: str, heading: str) -> str:
    return markdown.split(heading, 1)[1].split("\n#", 1)[0]


# --- probability of improvement and IQM, by hand ------------------------------------------------------------


def test_probability_of_improvement_by_hand(few_reps):
    # task 0: A 1..5 against B all 3: A above in 2 x 5 pairs, tied in 5 -> (10 + 2.5) / 25 = 0.5
    # task 1: A 10..14 against B 0, 1, 2, 3, 20: each A above 4 of the 5 -> 20 / 25 = 0.8; mean over tasks 0.65
    a = np.array([[1, 10], [2, 11], [3, 12], [4, 13], [5, 14]], dtype=float)
    b = np.array([[3, 0], [3, 1], [3, 2], [3, 3], [3, 20]], dtype=float)
    assert aggregate.probability_of_improvement(a, b, with_ci=False).point == pytest.approx(0.65, abs=1e-12)
    # A above B in every pair of every task: every resample says 1, the CI is the point [1, 1]
    dominated = aggregate.probability_of_improvement(b + 100.0, b)
    assert (dominated.point, dominated.low, dominated.high) == (1.0, 1.0, 1.0)


def test_bootstrap_is_reproducible_and_leaves_the_global_rng_alone(few_reps):
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    np.random.seed(123)
    before = np.random.get_state()
    first = aggregate.probability_of_improvement(a, b)
    after = np.random.get_state()
    assert np.array_equal(after[1], before[1]) and after[2:] == before[2:], "the caller's global RNG state is restored"
    np.random.rand()  # whatever was drawn before, the estimate is the same
    assert aggregate.probability_of_improvement(a, b) == first
    assert first.low <= first.point <= first.high


def test_iqm_by_hand(few_reps):
    # 8 scores 0..7: the 25% trimmed mean drops 2 at each end -> mean(2, 3, 4, 5) = 3.5
    scores = np.arange(8, dtype=float).reshape(4, 2)
    assert aggregate.interquartile_mean(scores, with_ci=False).point == 3.5
    constant = aggregate.interquartile_mean(np.full((5, 2), 0.25))
    assert (constant.point, constant.low, constant.high) == (0.25, 0.25, 0.25)


def _two_task_grid(root: Path, sac_tasks=("T1", "T2"), sac_seeds=5) -> None:
    """
    T1: untrained 0 in every run; meso ends at 10 .. 50 (mean 30, the reference), sac at 0 .. 40.
    T2: untrained -100; meso ends at -90 .. -50 (mean -70, the reference), sac 5 below each of meso's.
    """
    for seed in range(5):
        _write_run(root, "T1", "meso", seed, [0.0, 5.0, 10.0 * (seed + 1)])
        _write_run(root, "T2", "meso", seed, [-100.0, -95.0, -90.0 + 10.0 * seed])
    for seed in range(sac_seeds):
        if "T1" in sac_tasks:
            _write_run(root, "T1", "sac", seed, [0.0, 5.0, 10.0 * seed])
        if "T2" in sac_tasks:
            _write_run(root, "T2", "sac", seed, [-100.0, -95.0, -95.0 + 10.0 * seed])


def test_aggregates_of_a_made_up_grid_by_hand(tmp_path, few_reps):
    _two_task_grid(tmp_path)
    report.write_report(tmp_path)
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    across = _section(markdown, "## Across tasks")
    assert "| T1 | 0.0 | 30.0 | made up for T1 |" in across
    assert "| T2 | -100.0 | -70.0 | made up for T2 |" in across
    # normalised: meso 1/3, 2/3, 1, 4/3, 5/3 on both tasks; IQM of the 10 = mean(2/3, 2/3, 1, 1, 4/3, 4/3) = 1
    # sac: 0 .. 4/3 on T1, 1/6 .. 3/2 on T2; IQM = mean(1/3, 1/2, 2/3, 5/6, 1, 7/6) = 0.75
    iqm_rows = {
        line.split("|")[1].strip(): line.split("|")[2:5] for line in _section(markdown, "### IQM").splitlines()[4:] if line
    }
    assert [cell.strip() for cell in iqm_rows["meso"][:2]] == ["5", "1.000"]
    assert [cell.strip() for cell in iqm_rows["sac"][:2]] == ["5", "0.750"]
    # P(meso > sac): T1 15 wins and 4 ties of 25 pairs = 0.68; T2 15 wins of 25 = 0.6; mean 0.64
    pair = next(line for line in _section(markdown, "### Probability of improvement").splitlines() if "meso vs sac" in line)
    assert "P(meso > sac) = 0.640 [" in pair and "(2 tasks, 5 vs 5 seeds per task;" in pair
    low, high = (float(x) for x in pair.split("[")[1].split("]")[0].split(","))
    assert low <= 0.64 <= high < 1.0 and low < 0.5
    # the 95% CI holds 0.5, so the wider Bonferroni CI (6 rows: the 6 claims of the one pair) holds it too
    verdict = "inconclusive"
    assert "Bonferroni over 6 rows), the same under bootstrap seeds 0-4" in pair and "**inconclusive**" in pair
    claims = _section(markdown, "### meso vs sac")
    total = next(line for line in claims.splitlines() if line.startswith("| across 2 tasks") and RETURN_CLAIM in line)
    assert f"**{verdict}**" in total and "P(meso > sac) = 0.640 [" in total
    # control cost is measured on neither task: no aggregate verdict
    assert f"| across 2 tasks | {CLAIMS[2].text} | outside the family | **n/a** |" in claims
    for name in ("profiles", "sample_efficiency"):
        assert (tmp_path / FIGURES_DIR / FIGURE_FILES[name]).stat().st_size > 5_000


# --- the verdict rule at its edges -----------------------------------------------------------------------


def test_an_aggregate_verdict_that_depends_on_the_bootstrap_seed_is_inconclusive(monkeypatch):
    # Under seed 0 the CI lies above 0.5, under the others it touches it: no stable verdict
    def fake(scores_a, scores_b, with_ci=True, seed=0, confidence=0.95):
        return aggregate.Estimate(0.7, 0.52 if seed == 0 else 0.5, 0.9)

    monkeypatch.setattr(aggregate, "probability_of_improvement", fake)
    values = {"T": [1.0, 2.0, 3.0, 4.0, 5.0]}
    result = aggregate.compare(values, values, ["T"], ("a", "b"), family_size=4)
    assert result.verdict == "inconclusive"
    assert "98.75% level (Bonferroni over 4 rows)" in result.text and "no (holds under 1, inconclusive under 4)" in result.text
    monkeypatch.setattr(aggregate, "probability_of_improvement", lambda *args, **kwargs: aggregate.Estimate(0.7, 0.52, 0.9))
    assert aggregate.compare(values, values, ["T"], ("a", "b"), family_size=4).verdict == "holds"


def test_aggregate_verdict_edges():
    assert aggregate.aggregate_verdict(0.5000001, 0.9) == "holds"
    assert aggregate.aggregate_verdict(0.5, 0.9) == "inconclusive"  # touching 0.5 includes it
    assert aggregate.aggregate_verdict(0.1, 0.5) == "inconclusive"
    assert aggregate.aggregate_verdict(0.1, 0.4999999) == "contradicted"
    assert aggregate.aggregate_verdict(0.5, 0.5) == "inconclusive"


def test_a_ci_that_touches_half_is_inconclusive(few_reps):
    # One task; B is 1 in every run, A is 1 in four runs and 2 in one: P(A > B) = (4 x 5 x 1/2 + 5) / 25 = 0.6. A
    # resample of A without its 2 (probability 0.8^5 = 0.33 > 2.5%) gives exactly 0.5: the CI's lower end is 0.5
    a = {"T": [1.0, 1.0, 1.0, 1.0, 2.0]}
    b = {"T": [1.0] * 5}
    result = aggregate.compare(a, b, ["T"], ("A", "B"))
    assert result.estimate.point == pytest.approx(0.6, abs=1e-12)
    assert result.estimate.low == 0.5 and result.estimate.high > 0.5
    assert result.verdict == "inconclusive"


def test_fewer_than_5_seeds_or_a_missing_task_give_no_verdict(few_reps):
    five = {"T1": [1.0, 2.0, 3.0, 4.0, 5.0], "T2": [1.0, 2.0, 3.0, 4.0, 5.0]}
    four = {task: values[:4] for task, values in five.items()}
    few = aggregate.compare(five, four, ["T1", "T2"], ("A", "B"))
    assert few.verdict == "no verdict" and not few.estimate.has_ci
    # per task: A (1 .. 5) above B (1 .. 4) in 0 + 1 + 2 + 3 + 4 = 10 of 20 pairs, tied in 4 -> 12 / 20 = 0.6
    assert few.text == "P(A > B) = 0.600 (2 tasks, 5 vs 4 seeds per task; no CI and no verdict below 5 seeds per side)"
    missing = aggregate.compare(five, {"T1": five["T1"]}, ["T1", "T2"], ("A", "B"))
    assert (missing.verdict, missing.text) == ("no verdict", "P(A > B) not computed: B: no value on T2")
    uneven = aggregate.compare(five, {"T1": five["T1"], "T2": five["T2"][:4]}, ["T1", "T2"], ("A", "B"))
    assert uneven.verdict == "no verdict" and "different numbers of runs per task (T1: 5, T2: 4)" in uneven.text
    unmeasured = aggregate.compare(five, {"T1": five["T1"]}, ["T1", "T2", "T3"], ("A", "B"))
    assert (unmeasured.verdict, unmeasured.text) == ("n/a", "not measured on T3")


def test_the_report_gives_no_aggregate_verdict_without_every_task_or_5_seeds(tmp_path, few_reps):
    _two_task_grid(tmp_path / "missing", sac_tasks=("T1",))
    _two_task_grid(tmp_path / "few", sac_seeds=4)
    for grid, why in [("missing", "sac: no value on T2"), ("few", "(2 tasks, 5 vs 4 seeds per task; no CI and no verdict")]:
        report.write_report(tmp_path / grid)
        claims = _section((tmp_path / grid / report.REPORT_FILE).read_text(), "### meso vs sac")
        total = next(line for line in claims.splitlines() if line.startswith("| across 2 tasks") and RETURN_CLAIM in line)
        assert "| **no verdict** |" in total and why in total, total


# --- Holm's correction ----------------------------------------------------------------------------------------


def test_holm_on_known_p_values():
    # m = 4: sorted 0.005 <= 0.05/4, 0.01 <= 0.05/3, then 0.03 > 0.05/2 stops: 0.04 is kept although <= 0.05
    assert aggregate.holm_rejections([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]
    assert aggregate.holm_rejections([0.01, 0.02, 0.03]) == [True, True, True]  # 0.0167, 0.025, 0.05
    assert aggregate.holm_rejections([0.0125, 0.5, 0.5, 0.5]) == [True, False, False, False]  # p = alpha / m rejects
    assert aggregate.holm_rejections([0.02, 0.021, 0.04, 0.045]) == [False] * 4  # the first fails: none
    assert aggregate.holm_rejections([0.03, 0.04], alpha=0.1) == [True, True]
    assert aggregate.holm_rejections([]) == []


def test_the_claims_section_counts_its_cells_and_corrects_them(tmp_path, few_reps):
    # one task: meso's return far above sac's (p < 1e-4); its smoothness 0.10-0.14 against sac's: the same values
    for seed in range(5):
        _write_run(tmp_path, "T", "meso", seed, [0.0, 50.0, 100.0 + seed])
        _write_run(tmp_path, "T", "sac", seed, [0.0, 40.0, 50.0 + seed])
    report.write_report(tmp_path)
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    # judged: return, smoothness and policy std (control cost: not measured; Q spikiness: no evaluation after the
    # warm-up's two); no plan.yml, so all three are exploratory and all are in Holm's family
    assert "**3 cells are in Holm's family.**" in markdown and "**No analysis plan** (no plan.yml in" in markdown
    claims = _section(markdown, "### meso vs sac")
    cells = {
        line.split("|")[2].strip(): [c.strip() for c in line.split("|")[3:9]]
        for line in claims.splitlines()
        if line.startswith("| T ")
    }
    plan, verdict, holm, _, difference, p_values = cells[RETURN_CLAIM]
    assert (plan, verdict, holm) == ("exploratory", "**holds**", "**holds**")
    # 100 + seed vs 50 + seed: a difference of 50 exactly, every seed; the permutation test's floor, 2/252
    assert difference.startswith("50 [") and p_values == "< 0.0001 / 0.0079 (exact); paired t: < 0.0001"
    # the same smoothness and std on both sides: p = 1, inconclusive either way
    smoother = CLAIMS[1].text
    assert (
        cells[smoother][1:3] == ["**inconclusive**", "**inconclusive**"] and cells[smoother][5] == "1 / 1 (exact); paired t: 1"
    )
    assert cells[CLAIMS[2].text][1:3] == ["**n/a**", "-"]
    assert cells[CLAIMS[5].text][1:3] == ["**n/a**", "-"]


# --- honest intervals and panels ----------------------------------------------------------------------------------


def test_below_5_seeds_tables_and_figures_show_ranges(tmp_path, monkeypatch, few_reps):
    for seed in range(2):
        _write_run(tmp_path, "T", "meso", seed, [0.0, 5.0, 10.0 + 10.0 * seed])
        _write_run(tmp_path, "T", "sac", seed, [0.0, 5.0, 30.0 + seed])
    titles = []
    save = figures_module.save_figure

    def save_and_keep_titles(fig, path):
        texts = [fig._suptitle.get_text() if fig._suptitle else "", *(ax.get_title() for ax in fig.axes)]
        titles.append(" ".join(texts).replace("\n", " "))
        save(fig, path)

    monkeypatch.setattr(figures_module, "save_figure", save_and_keep_titles)
    report.write_report(tmp_path)
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    table = _section(markdown, "## T\n")
    assert (
        "| meso | 2 | 200 | 15.0 | range [10.0, 20.0] |" in table and "| sac | 2 | 200 | 30.5 | range [30.0, 31.0] |" in table
    )
    assert "15 range [10, 20] vs 30.5 range [30, 31] (2 vs 2 seeds)" in _section(markdown, "### meso vs sac")
    assert "CI" not in " ".join(titles).replace("no CI", ""), titles
    assert sum("band: range of the seeds (min to max; below 5 seeds, no CI)" in title for title in titles) == 3
    # the IQM row: the range of the normalised scores, no CI; T's scale: 0 at 0, 1 at sac's 30.5
    # (the IQM of 2 values trims none: their mean, 15 / 30.5)
    assert "| meso | 2 | 0.492 | range [0.328, 0.656] (no CI) |" in markdown
    assert sum("no band: below 5 seeds per task" in title for title in titles) == 2


def test_band_note():
    assert band_note([5, 7]) == "band: 95% t-interval of the mean over seeds"
    assert band_note([2, 3]) == "band: range of the seeds (min to max; below 5 seeds, no CI)"
    assert "or the range (min to max) for a curve of fewer than 5 seeds" in band_note([5, 3])


def test_policy_std_panels_keep_each_kind_of_policy_apart():
    runs = [
        hand_made_run(pd.DataFrame({"timesteps": [0]}), algo=algo, zoo_algo=base)
        for algo, base in [
            ("meso", "meso"),
            ("sac", "sac"),
            ("meso-pathwise", "meso"),
            ("ppo", "ppo"),
            ("tqc", "tqc"),
            ("ars", "ars"),
        ]
    ]
    assert policy_families(runs) == [
        ("squashed Gaussian (std before tanh)", ["meso", "sac", "meso-pathwise", "tqc"]),
        ("unsquashed Gaussian (std in action units)", ["ppo"]),
        ("ars: a policy of its own kind", ["ars"]),
    ]


# --- trained steps and runs that did not train ----------------------------------------------------------------


def test_trained_steps_and_runs_that_did_not_train(tmp_path, few_reps):
    for seed in range(5):
        _write_run(tmp_path, "T", "meso", seed, [0.0, 50.0, 100.0 + seed], trained_steps=200, gradient_steps=150)
        # sac's seed 4 took no gradient step: marked, and kept out of the claims (4 seeds left: no verdict)
        _write_run(
            tmp_path, "T", "sac", seed, [0.0, 40.0, 50.0 + seed], trained_steps=200, gradient_steps=0 if seed == 4 else 150
        )
    _write_run(tmp_path, "T", "td3", 0, [0.0, 1.0, 2.0])  # an older run: nothing recorded
    report.write_report(tmp_path)
    markdown = (tmp_path / report.REPORT_FILE).read_text()
    table = _section(markdown, "## T\n")
    assert "| meso | 5 | 200 |" in table and table.split("| meso | 5 | 200 |")[1].split("\n")[0].endswith("| 200 | 150 |")
    assert "| sac | 4 | 200 | 51.5 | range [50.0, 53.0] |" in table
    assert "| sac (**did not train**) | 1 | 200 | 54.0 | range [54.0, 54.0] |" in table
    assert table.split("| td3 | 1 |")[1].split("\n")[0].endswith("| not recorded | not recorded |")
    assert "Did not train (0 gradient steps): `sac/T/4`." in markdown
    claims = _section(markdown, "### meso vs sac")
    return_row = next(line for line in claims.splitlines() if line.startswith("| T ") and RETURN_CLAIM in line)
    assert "**too few seeds for a verdict**" in return_row and "(5 vs 4 seeds)" in return_row
    summary = pd.read_csv(tmp_path / report.SUMMARY_FILE)
    assert summary[["algo", "n_seeds", "did_not_train"]].values.tolist() == [
        ["meso", 5, False],
        ["sac", 4, False],
        ["sac", 1, True],
        ["td3", 1, False],
    ]
    assert steps_text([(0, 100), (1, None)]) == "100 (not recorded for seed 1)"


# --- the evidence at a glance (benchmarks/at_a_glance.py) -----------------------------------------------------


def _at_a_glance():
    spec = importlib.util.spec_from_file_location(
        "at_a_glance", Path(__file__).parent.parent / "benchmarks" / "at_a_glance.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_at_a_glance_reads_the_return_row_across_tasks(tmp_path, few_reps):
    at_a_glance = _at_a_glance()
    _two_task_grid(tmp_path)
    report.write_report(tmp_path, claims=[("meso", "sac"), ("meso", "td3")])
    (verdict, missing) = at_a_glance.return_verdicts(read_report_data(tmp_path))
    assert re.fullmatch(r"P\(meso > sac\) = 0\.640 \[\d\.\d{3}, \d\.\d{3}\]: \*\*(holds|inconclusive)\*\*", verdict), verdict
    assert missing == "`meso` vs `td3`: no finished runs of `td3`"
    # T1 and T2 ran 200 steps: 0.02% of the paper's 1M
    assert at_a_glance.budget(read_report_data(tmp_path)) == ("0.02% (0.2k steps), each its own schedule", 2)
    readme = f"intro\n{at_a_glance.START}\nold\n{at_a_glance.END}\nrest\n"
    assert at_a_glance.with_block(readme, "new") == f"intro\n{at_a_glance.START}\nnew\n{at_a_glance.END}\nrest\n"
    with pytest.raises(SystemExit):
        at_a_glance.with_block("no markers", "new")


def test_report_json_holds_the_report_s_tables_unrounded(tmp_path, few_reps):
    _two_task_grid(tmp_path)
    report.write_report(tmp_path, claims=[("meso", "sac"), ("meso", "td3")])
    data = read_report_data(tmp_path)
    assert data.runs == {"finished": 20, "paused": 0, "failed": 0, "left_out": 0}
    summary = pd.read_csv(tmp_path / report.SUMMARY_FILE)
    assert [(row["env"], row["algo"], row["n_seeds"]) for row in data.summary] == [
        ("T1", "meso", 5),
        ("T1", "sac", 5),
        ("T2", "meso", 5),
        ("T2", "sac", 5),
    ]
    # summary.csv and claims.csv write 16 significant digits, report.json every digit of the float
    for column in ("final_return_mean", "ci_low", "ci_high", "wall_time_s"):
        assert [row[column] for row in data.summary] == pytest.approx(summary[column].tolist(), rel=1e-15), column
    # meso on T1 ends at 10 .. 50 (a 200-step run's final window starts at step 180: its last evaluation alone)
    assert data.summary[0]["final_return_mean"] == 30.0
    claims = pd.read_csv(tmp_path / report.CLAIMS_FILE)
    # The verdicts as text ("n/a" too, which pandas would read as a missing value); a pair without runs has no task
    texts = pd.read_csv(tmp_path / report.CLAIMS_FILE, keep_default_na=False)
    keys = ["task", "measure", "verdict"]
    in_json = [tuple(row[key] or "" for key in keys) for row in data.claims]
    assert in_json == list(texts[keys].itertuples(index=False, name=None))
    (across, missing) = across_tasks(data, "final_return")
    # The probability of improvement unrounded, as the numbers round it
    assert across["numbers"].startswith(
        f"P(meso > sac) = {across['probability']:.3f} [{across['probability_low']:.3f}, {across['probability_high']:.3f}]"
    )
    assert across["welch_p"] is None and missing["verdict"] == "no claims table" and missing["probability"] is None
    per_task = next(row for row in data.claims if row["task"].startswith("T1") and row["measure"] == "final_return")
    assert per_task["welch_p"] == pytest.approx(claims.loc[claims["task"] == per_task["task"], "welch_p"].iloc[0], rel=1e-15)


def test_a_missing_or_foreign_report_json_is_refused_with_the_fix(tmp_path):
    with pytest.raises(ReportDataError, match=f"{REPORT_DATA_FILE}: cannot be read .*; regenerate it: sb3-meso report"):
        read_report_data(tmp_path)
    (tmp_path / REPORT_DATA_FILE).write_text('{"format": 0}')
    with pytest.raises(ReportDataError, match="format 0, not 1; regenerate it"):
        read_report_data(tmp_path)


# --- verdicts at several budgets, side by side (benchmarks/verdicts_by_budget.py) ----------------------------


def test_verdicts_by_budget_side_by_side(tmp_path, few_reps, monkeypatch):
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "verdicts_by_budget.py"
    spec = importlib.util.spec_from_file_location("verdicts_by_budget", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    short, long = tmp_path / "short", tmp_path / "long"
    for seed in range(5):
        for env in ("EnvA-v0", "EnvB-v0"):
            # short budget: a tie everywhere; long budget: meso far ahead on EnvA only
            _write_run(short, env, "meso", seed, [0.0, 10.0 + seed])
            _write_run(short, env, "sac", seed, [0.0, 10.0 + seed])
            ahead = 100.0 if env == "EnvA-v0" else 0.0
            _write_run(long, env, "meso", seed, [0.0, 5.0, 10.0 + seed + ahead])
            _write_run(long, env, "sac", seed, [0.0, 5.0, 10.0 + seed])
    (long / "EnvB-v0" / "sac" / "seed_9").mkdir()  # a run that never finished: listed, not used
    lines = module.side_by_side({"short": short, "long": long}, "meso", "sac", ["EnvA-v0", "EnvB-v0"])
    rows = {tuple(cell.strip() for cell in line.split("|")[1:3]): line for line in lines if line.startswith("| Env")}
    assert "**inconclusive** (100 steps)" in rows[("EnvA-v0", RETURN_CLAIM)].split("|")[3]
    assert "**holds** (200 steps)" in rows[("EnvA-v0", RETURN_CLAIM)].split("|")[5]
    assert "**inconclusive** (200 steps)" in rows[("EnvB-v0", RETURN_CLAIM)].split("|")[5]
    # each cell is the report's own verdict for that folder
    runs, _, _ = load_runs(long)
    per_task, _ = claim_rows(runs, "meso", "sac", comparisons(runs))
    (env_a_return,) = [row for row in per_task if row.task.startswith("EnvA-v0") and row.claim.text == RETURN_CLAIM]
    assert env_a_return.numbers in rows[("EnvA-v0", RETURN_CLAIM)]
    assert any(line.startswith("| across 2 tasks | " + RETURN_CLAIM) for line in lines)
    assert "short (" in "\n".join(lines) and "nothing left out" in "\n".join(lines)
    assert any("seed_9" in line for line in lines) and any(
        line.startswith("long (") and "1 left out" in line for line in lines
    )
    with pytest.raises(SystemExit, match="no finished runs of EnvC-v0/meso"):
        module.side_by_side({"short": short}, "meso", "sac", ["EnvC-v0"])
