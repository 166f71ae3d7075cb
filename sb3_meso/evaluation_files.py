"""
The files the paper's measures are written to (:class:`~sb3_meso.callbacks.PaperMetricsCallback`) and read from
(the results store, the report): their names and ``evaluations.csv``'s columns, in a module that imports nothing, so
that reading results loads no torch.
"""

EVALUATION_FIELDS = (
    "timesteps",
    "wall_time_s",
    "n_episodes",
    "mean_return",
    "std_return",
    "mean_ep_length",
    "action_smoothness",
    "ctrl_reward",
    "policy_std",
    "q_min_mean",
    "alpha",
    "alpha_prime",
    "log_prob_mean",
)
EVALUATIONS_FILE = "evaluations.csv"
ACTION_DIFFS_FILE = "action_diffs.csv"
