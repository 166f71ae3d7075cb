# The grid's analysis plan, as `sb3-meso report` reads it. Transcribed on 2026-12-22 (sitting 2), before any report
# of the grid, from the plan in README.md ("Claims and tests (fixed)"), unchanged. fixed_at is the time of the commit
# that fixed that plan, a2ec7ca, before the first run started (02:10:13 UTC).
fixed_at: "2026-12-22T02:08:28+00:00"
pairs: ["meso:sac", "meso-w1:sac", "meso:meso-w1"]
# return: the mean over the evaluations of the stage's last 10%; control cost: the last evaluation's 10-episode mean
# of the episode sum of reward_ctrl; steps to 5000 and 2500, censored at the next evaluation
claims: [final_return, steps_to_5000, steps_to_2500, ctrl_reward]
thresholds: {Humanoid-v5: [5000, 2500]}
# both at p < 0.05 in the same direction; Holm over the 12 cells of a stage, on the Welch p-values
tests: [welch, permutation]
multiplicity: holm
alpha: 0.05
