"""What stops training when a gradient step goes non-finite, and the error that says why."""

from typing import Any

import numpy as np
import torch as th


class TrainingDivergedError(FloatingPointError):
    """A gradient step gave a non-finite loss or temperature: training stops, since every later step would too."""


def _non_finite_counts(values: Any) -> int:
    """How many entries of a replay-buffer array (or of each array of a Dict buffer) are NaN or infinite."""
    if isinstance(values, dict):
        return sum(_non_finite_counts(array) for array in values.values())
    return int(np.size(values) - np.count_nonzero(np.isfinite(values)))


def divergence_error(model: Any, non_finite_keys: list[str]) -> TrainingDivergedError:
    """
    The error that stops a MeSO model's training, with what went non-finite, when, and the likely cause: the
    environment (non-finite rewards or observations in the replay buffer) or the networks.

    :param model: the MeSO model whose gradient step gave non-finite values
    :param non_finite_keys: the ``train/`` keys that were not finite
    :return: the error to raise
    """
    buffer = model.replay_buffer
    filled = buffer.buffer_size if buffer.full else buffer.pos
    bad_rewards = _non_finite_counts(buffer.rewards[:filled])
    bad_observations = _non_finite_counts(
        {key: array[:filled] for key, array in buffer.observations.items()}
        if isinstance(buffer.observations, dict)
        else buffer.observations[:filled]
    )
    if bad_rewards or bad_observations:
        cause = (
            f"the replay buffer holds {bad_rewards} non-finite reward(s) and {bad_observations} non-finite "
            "observation value(s): the environment returned NaN or inf; fix or wrap it"
        )
    else:
        cause = (
            "the replay buffer's rewards and observations are all finite, so the networks diverged: "
            "try a lower learning rate or scaled rewards"
        )
    networks = {"actor": model.actor, "critic": model.critic}
    non_finite_networks = [
        name for name, net in networks.items() if not all(th.isfinite(param).all() for param in net.parameters())
    ]
    if non_finite_networks:
        cause += f"; non-finite parameters in: {', '.join(non_finite_networks)}"
    return TrainingDivergedError(
        f"{type(model).__name__}: training stopped at gradient step {model._n_updates} (environment step "
        f"{model.num_timesteps}): {', '.join(f'train/{key}' for key in non_finite_keys)} not finite. Likely cause: "
        f"{cause}."
    )
