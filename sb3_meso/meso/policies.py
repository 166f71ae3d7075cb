"""
MeSO's policies: SAC's actor-critic policies, with the twin critics optionally held as one ensemble.

``ensemble_critic=True`` (the default) stores the ``n_critics`` Q-networks as stacked weights evaluated with
batched matrix products, so a critic call is one kernel per layer instead of one per layer and critic, and the
optimizer and Polyak update see 2 tensors per layer instead of ``2 * n_critics``. The networks compute the same
functions as SB3's ``ContinuousCritic`` (``tests/test_ensemble_critic.py`` checks it);
``ensemble_critic=False`` builds exactly SB3 SAC's policy, on which MeSO reproduces SAC bit for bit.
"""

import itertools
import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers applied in one batched matrix product.

    :param n_members: number of stacked layers
    :param in_features: input size of each layer
    :param out_features: output size of each layer
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's initialisation, member by member (fan_in = in_features)
        bound = 1 / math.sqrt(self.weight.shape[1])
        for member in range(self.weight.shape[0]):
            nn.init.kaiming_uniform_(self.weight[member].T, a=math.sqrt(5))
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        """:param inputs: ``(n_members, batch, in_features)``; :return: ``(n_members, batch, out_features)``"""
        return th.bmm(inputs, self.weight) + self.bias


class EnsembleContinuousCritic(BaseModel):
    """
    SB3's ``ContinuousCritic`` (``n_critics`` Q-networks on one features extractor) with the Q-networks
    stacked into ``EnsembleLinear`` layers. Same constructor and the same ``forward`` result (a tuple of
    ``(batch, 1)`` Q-values); ``q_values`` returns them as one ``(batch, n_critics)`` tensor.

    :param observation_space: Observation space
    :param action_space: Action space
    :param net_arch: Network architecture of each Q-network
    :param features_extractor: Network to extract features
    :param features_dim: Number of features
    :param activation_fn: Activation function
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param n_critics: Number of critic networks to create.
    :param share_features_extractor: Whether the features extractor is shared or not
        between the actor and the critic (this saves computation time)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        sizes = [features_dim + get_action_dim(self.action_space), *net_arch, 1]
        layers: list[nn.Module] = []
        for in_features, out_features in itertools.pairwise(sizes):
            layers += [EnsembleLinear(n_critics, in_features, out_features), activation_fn()]
        self.q_networks = nn.Sequential(*layers[:-1])

    def _ensemble_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        qvalue_input = th.cat([features, actions], dim=1)
        return self.q_networks(qvalue_input.expand(self.n_critics, *qvalue_input.shape))

    def q_values(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: the ``n_critics`` Q-values, shape ``(batch, n_critics)``"""
        return self._ensemble_forward(obs, actions).squeeze(-1).T

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return self._ensemble_forward(obs, actions).unbind(0)


class MeSOPolicy(SACPolicy):
    """
    SAC's policy with an ensemble critic (see the module docstring). All of ``SACPolicy``'s arguments, plus:

    :param ensemble_critic: hold the critics as one ``EnsembleContinuousCritic`` (default) or build SB3's
        ``ContinuousCritic`` (the layout on which MeSO with ``beta=0`` equals SB3 SAC bit for bit).
        Unless ``optimizer_kwargs`` is given, Adam runs fused with the ensemble and multi-tensor (``foreach``)
        with SB3's layout. In both layouts ``nn.ReLU`` activations run in place (same numbers).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        *args: Any,
        ensemble_critic: bool = True,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ):
        self.ensemble_critic = ensemble_critic
        if optimizer_kwargs is None:
            # Both give Adam's update; the multi-tensor (foreach) kernel is bit-identical to SB3's default
            # single-tensor loop (tests/test_meso.py::test_sac_equivalence_bitwise), the fused one is not.
            optimizer_kwargs = {"fused": True} if ensemble_critic else {"foreach": True}
        super().__init__(observation_space, action_space, lr_schedule, *args, optimizer_kwargs=optimizer_kwargs, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # ReLU's backward only needs its output, and no layer here needs its pre-activation for its own
        # backward, so ReLU can overwrite it: bit-identical numbers, one activation buffer less per layer.
        for module in self.modules():
            if type(module) is nn.ReLU:
                module.inplace = True

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        if not self.ensemble_critic:
            return super().make_critic(features_extractor)
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleContinuousCritic(**critic_kwargs).to(self.device)  # type: ignore[return-value]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(ensemble_critic=self.ensemble_critic)
        return data


MlpPolicy = MeSOPolicy


class CnnPolicy(MeSOPolicy):
    """``MeSOPolicy`` with SB3's ``NatureCNN`` features extractor by default (image observations)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputPolicy(MeSOPolicy):
    """``MeSOPolicy`` with SB3's ``CombinedExtractor`` by default (Dict observations)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


__all__ = [
    "CnnPolicy",
    "EnsembleContinuousCritic",
    "MeSOPolicy",
    "MlpPolicy",
    "MultiInputPolicy",
    "SACPolicy",
]
