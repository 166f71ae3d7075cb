"""
MeSO's two forward-KL readings against SAC, from the raw files of two ``sb3-meso compare`` grids run with the same
command: one with ``forward_kl_gradient="score"`` (the default), one from before that parameter existed, whose
``meso`` runs are the ``"pathwise"`` reading and whose ``sac`` runs are the baseline.

    python benchmarks/forward_kl_table.py benchmarks/results/forward_kl benchmarks/results/short_budget

Per environment and per seed, at the last evaluation: the deterministic policy's return, the policy's std (Fig. 6),
the mean absolute difference of consecutive actions (Fig. 5), and the last logged ``train/ent_coef`` of the run's
log. The mean return comes with its 95% t-interval over seeds (the report's own statistics code).
"""

import argparse
import re
from pathlib import Path
from typing import Any

import numpy as np

from sb3_meso.experiments.report.runs import Run, load_runs
from sb3_meso.experiments.report.stats import t_interval

ENT_COEF_LINE = re.compile(r"^\|\s+ent_coef\s+\|\s+(\S+)\s+\|")


def last_ent_coef(log_file: Path) -> float:
    """The last ``train/ent_coef`` value SB3's stdout logger printed to a run's log."""
    values = [float(match.group(1)) for line in log_file.read_text().splitlines() if (match := ENT_COEF_LINE.match(line))]
    if not values:
        raise ValueError(f"{log_file}: no train/ent_coef line")
    return values[-1]


def rows_of(runs: list[Run], label: str, algo: str) -> list[dict[str, Any]]:
    rows = []
    for run in sorted((r for r in runs if r.algo == algo), key=lambda r: (r.env_id, r.seed)):
        final = run.evaluations.iloc[-1]
        if int(final["timesteps"]) != run.n_timesteps:
            raise ValueError(f"{run.path}: last evaluation at {final['timesteps']}, budget {run.n_timesteps}")
        rows.append(
            {
                "env": run.env_id,
                "variant": label,
                "seed": run.seed,
                "return": float(final["mean_return"]),
                "policy_std": float(final["policy_std"]),
                "action_diff": float(final["action_smoothness"]),
                "ent_coef": last_ent_coef(run.path / "log.txt"),
            }
        )
    return rows


def per_seed(values: list[float], fmt: str) -> str:
    return " ".join(format(v, fmt) for v in values)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("score_grid", help="grid of MeSO with forward_kl_gradient='score'")
    parser.add_argument("pathwise_grid", help="grid of MeSO before forward_kl_gradient existed ('pathwise'), with SAC")
    args = parser.parse_args(argv)

    score_runs, score_failed, score_incomplete = load_runs(args.score_grid)
    pathwise_runs, pathwise_failed, pathwise_incomplete = load_runs(args.pathwise_grid)
    rows = [
        *rows_of(score_runs, "MeSO score", "meso"),
        *rows_of(pathwise_runs, "MeSO pathwise", "meso"),
        *rows_of(pathwise_runs, "SAC", "sac"),
    ]
    failed = [*score_failed, *(r for r in pathwise_failed if r.algo in ("meso", "sac"))]
    print(
        "| env | variant | seeds | final return, mean [95% t-interval] | policy std per seed (mean) | "
        "mean abs. action difference per seed (mean) | final ent_coef per seed (mean) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for env in sorted({row["env"] for row in rows}):
        for variant in ("MeSO score", "MeSO pathwise", "SAC"):
            group = [row for row in rows if row["env"] == env and row["variant"] == variant]
            if not group:
                continue
            returns = [row["return"] for row in group]
            low, high = t_interval(returns)
            columns = {key: [row[key] for row in group] for key in ("policy_std", "action_diff", "ent_coef")}
            print(
                f"| {env} | {variant} | {' '.join(str(row['seed']) for row in group)} | "
                f"{np.mean(returns):.1f} [{low:.1f}, {high:.1f}] | "
                f"{per_seed(columns['policy_std'], '.3f')} ({np.mean(columns['policy_std']):.3f}) | "
                f"{per_seed(columns['action_diff'], '.3f')} ({np.mean(columns['action_diff']):.3f}) | "
                f"{per_seed(columns['ent_coef'], '.3f')} ({np.mean(columns['ent_coef']):.3f}) |"
            )
    for run in failed:
        print(f"\nFAILED: {run.algo} {run.env_id} seed {run.seed}: {run.error or 'see its log.txt'}")
    for path, problems in [*score_incomplete, *pathwise_incomplete]:
        print(f"\nLEFT OUT (incomplete or damaged): {path}: {'; '.join(problems)}")


if __name__ == "__main__":
    main()
