"""
MeSO's gradient step for MLP policies with the networks' gradients written out in closed form.

Autograd records a graph and allocates every intermediate anew at each step; for the small MLPs of continuous
control, that bookkeeping and the ~100 separate kernels around the matrix products are a large share of the
step (``docs/performance.md`` has the profile). ``FusedMlpUpdate`` computes the same losses and gradients as
``MeSO._gradient_step`` for the common policy: ``MlpPolicy`` with ReLU layers, the ensemble critic, and a
squashed Gaussian without gSDE. It uses explicit matrix products into buffers that are reused from step to
step, and batches what shares weights: one actor pass over ``s`` and ``s'``, and one critic pass over
``a_1..a_K``. The gradients go to the model's own optimizers. ``tests/test_fused_update.py`` checks it against
the autograd step.

Notation: for a layer ``z = x W + b`` followed by ``h = relu(z)``, the backward pass is ``dW = x^T dz``,
``db = sum_rows(dz)``, ``dx = dz W^T`` and ``dz = dh * [h > 0]``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn
from torch.distributions import Normal

from sb3_meso.meso.policies import TANH_EPSILON, EnsembleContinuousCritic, EnsembleLinear, squashed_log_prob

if TYPE_CHECKING:
    from sb3_meso.meso.meso import MeSO

_relu_backward = th.ops.aten.threshold_backward.grad_input


def _is_relu_mlp(layers: nn.Sequential, linear_type: type[nn.Module], last_is_linear: bool) -> bool:
    """``layers`` is ``[linear, ReLU] * n`` (``last_is_linear``: ``[linear, ReLU] * n + [linear]``)."""
    modules = list(layers)
    if last_is_linear:
        if not modules or type(modules[-1]) is not linear_type:
            return False
        modules = modules[:-1]
    return len(modules) % 2 == 0 and all(
        type(linear) is linear_type and type(relu) is nn.ReLU for linear, relu in zip(modules[::2], modules[1::2], strict=True)
    )


def fused_update_unsupported(model: MeSO) -> str | None:
    """Why ``FusedMlpUpdate`` cannot run ``model``'s update, or ``None`` when it can."""
    actor, critic = model.actor, model.critic
    if model.use_sde:
        return "gSDE"
    if not isinstance(critic, EnsembleContinuousCritic) or not isinstance(model.critic_target, EnsembleContinuousCritic):
        return "SB3's critic layout (ensemble_critic=False)"
    extractors = (actor.features_extractor, critic.features_extractor, model.critic_target.features_extractor)
    if any(type(extractor) is not FlattenExtractor for extractor in extractors):
        return "a features extractor other than FlattenExtractor"
    if not _is_relu_mlp(actor.latent_pi, nn.Linear, last_is_linear=False) or type(actor.mu) is not nn.Linear:
        return "an actor that is not a ReLU MLP"
    if not _is_relu_mlp(critic.q_networks, EnsembleLinear, last_is_linear=True):
        return "a critic that is not a ReLU MLP"
    return None


class FusedMlpUpdate:
    """One MeSO gradient step computed without autograd, into reused buffers (see the module docstring)."""

    def __init__(self) -> None:
        self._buffers: dict[str, th.Tensor] = {}

    def _buffer(self, name: str, *shape: int, like: th.Tensor) -> th.Tensor:
        buffer = self._buffers.get(name)
        if buffer is None or buffer.shape != shape or buffer.dtype != like.dtype or buffer.device != like.device:
            buffer = self._buffers[name] = th.empty(shape, dtype=like.dtype, device=like.device)
        return buffer

    @staticmethod
    def _grad(param: nn.Parameter) -> th.Tensor:
        if param.grad is None:
            param.grad = th.empty_like(param)
        return param.grad

    def _actor_forward(
        self, actor: nn.Module, features: th.Tensor, head_weight: th.Tensor, head_bias: th.Tensor
    ) -> tuple[list[th.Tensor], th.Tensor, th.Tensor]:
        """Hidden activations ``[features, h_1, ..., h_L]``, the Gaussian's mean and its unclamped log std."""
        activations = [features]
        for depth, linear in enumerate(list(actor.latent_pi)[::2]):
            out = self._buffer(f"actor_{depth}", features.shape[0], linear.out_features, like=features)
            activations.append(th.addmm(linear.bias, activations[-1], linear.weight.T, out=out).relu_())
        # Both heads (mu, log_std) in one product
        mean, log_std = th.addmm(head_bias, activations[-1], head_weight.T).chunk(2, dim=1)
        return activations, mean, log_std

    def _ensemble_linear(self, layer: EnsembleLinear, inputs: th.Tensor, out: th.Tensor) -> th.Tensor:
        """``inputs @ W + b`` per member into ``out``; one matrix-vector product per member for a single output."""
        if layer.weight.shape[2] > 1:
            return th.baddbmm(layer.bias, inputs, layer.weight, out=out)
        # A batched product with one output column is slower than the members' matrix-vector products.
        for member in range(layer.weight.shape[0]):
            th.addmv(layer.bias[member, 0], inputs[member], layer.weight[member, :, 0], out=out[member, :, 0])
        return out

    def _critic_forward(
        self, critic: EnsembleContinuousCritic, q_input: th.Tensor, name: str
    ) -> tuple[list[th.Tensor], th.Tensor]:
        """Hidden activations ``[h_1, ..., h_L]`` (each ``(n_critics, batch, width)``) and Q, ``(n_critics, batch, 1)``."""
        layers = list(critic.q_networks)[::2]
        hidden = q_input.expand(critic.n_critics, *q_input.shape)
        activations = []
        for depth, layer in enumerate(layers):
            out = self._buffer(f"{name}_{depth}", critic.n_critics, q_input.shape[0], layer.weight.shape[2], like=q_input)
            hidden = self._ensemble_linear(layer, hidden, out)
            if depth < len(layers) - 1:
                activations.append(hidden.relu_())
        return activations, hidden

    def _critic_backward(
        self,
        critic: EnsembleContinuousCritic,
        q_input: th.Tensor,
        activations: list[th.Tensor],
        grad_q: th.Tensor,
        weight_grads: bool,
    ) -> th.Tensor:
        """
        Backward pass of ``_critic_forward`` from ``dL/dQ`` (``(n_critics, batch, 1)``). With ``weight_grads``, the
        parameters' gradients are written to their ``.grad``. Returns ``dL/dz`` of the first layer.
        """
        layers = list(critic.q_networks)[::2]
        grad = grad_q
        for depth in range(len(layers) - 1, -1, -1):
            layer = layers[depth]
            single_output = layer.weight.shape[2] == 1
            if weight_grads:
                layer_input = activations[depth - 1] if depth > 0 else q_input.expand(critic.n_critics, *q_input.shape)
                weight_grad = self._grad(layer.weight)
                if single_output:
                    for member in range(critic.n_critics):
                        th.mv(layer_input[member].T, grad[member, :, 0], out=weight_grad[member, :, 0])
                else:
                    th.bmm(layer_input.transpose(1, 2), grad, out=weight_grad)
                th.sum(grad, dim=1, keepdim=True, out=self._grad(layer.bias))
            if depth > 0:
                grad_hidden = self._buffer(f"critic_grad_{depth}", *activations[depth - 1].shape, like=grad)
                # dx = dz W^T; with a single output column that is an outer product, i.e. a broadcast product
                if single_output:
                    th.mul(grad, layer.weight.transpose(1, 2), out=grad_hidden)
                else:
                    th.bmm(grad, layer.weight.transpose(1, 2), out=grad_hidden)
                grad = _relu_backward(grad_hidden, activations[depth - 1], 0, grad_input=grad_hidden)
        return grad

    def _actor_backward(
        self,
        actor: nn.Module,
        activations: list[th.Tensor],
        head_weight: th.Tensor,
        grad_mean: th.Tensor,
        grad_log_std: th.Tensor,
    ) -> None:
        """Backward pass of ``_actor_forward`` (rows of ``activations`` matching the gradients), into ``.grad``."""
        latent = activations[-1]
        for head, grad in ((actor.mu, grad_mean), (actor.log_std, grad_log_std)):
            th.mm(grad.T, latent, out=self._grad(head.weight))
            th.sum(grad, dim=0, out=self._grad(head.bias))
        linears = list(actor.latent_pi)[::2]
        if not linears:
            return
        grad_head = th.cat([grad_mean, grad_log_std], dim=1)
        grad = th.mm(grad_head, head_weight, out=self._buffer("actor_grad_head", *latent.shape, like=latent))
        for depth in range(len(linears) - 1, -1, -1):
            grad = _relu_backward(grad, activations[depth + 1], 0, grad_input=grad)
            th.mm(grad.T, activations[depth], out=self._grad(linears[depth].weight))
            th.sum(grad, dim=0, out=self._grad(linears[depth].bias))
            if depth > 0:
                grad = th.mm(
                    grad, linears[depth].weight, out=self._buffer(f"actor_grad_{depth}", *activations[depth].shape, like=grad)
                )

    @th.no_grad()
    def gradient_step(
        self,
        model: MeSO,
        replay_data: ReplayBufferSamples,
        discounts: th.Tensor | float,
        alpha_prime_factor: float,
        n_ratio_samples: int,
        stats: dict[str, list[th.Tensor]],
    ) -> None:
        """
        The update of ``MeSO._gradient_step``, with the same random draws and optimizer steps in the same
        order. Logged values are appended to ``stats`` as tensors.
        """
        actor, critic = model.actor, model.critic
        batch_size = replay_data.rewards.shape[0]
        obs = actor.extract_features(replay_data.observations, actor.features_extractor)
        next_obs = actor.extract_features(replay_data.next_observations, actor.features_extractor)

        # One actor pass over s and s' (same weights): a_1 ~ pi(.|s) and a' ~ pi(.|s'), reparameterised.
        head_weight = th.cat([actor.mu.weight, actor.log_std.weight])
        head_bias = th.cat([actor.mu.bias, actor.log_std.bias])
        activations, mean, log_std_raw = self._actor_forward(actor, th.cat([obs, next_obs]), head_weight, head_bias)
        std = log_std_raw.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()
        # Drawn in the autograd step's order (pi(.|s), then pi(.|s')), as torch.distributions draws them.
        noise = self._buffer("noise", *mean.shape, like=mean)
        noise[:batch_size].normal_()
        noise[batch_size:].normal_()
        gaussian_actions = mean + noise * std
        actions = th.tanh(gaussian_actions)
        log_prob_all = squashed_log_prob(Normal(mean, std, validate_args=False), gaussian_actions)
        log_prob, next_log_prob = log_prob_all[:batch_size].reshape(-1, 1), log_prob_all[batch_size:].reshape(-1, 1)
        mean_pi, std_pi = mean[:batch_size], std[:batch_size]
        stats["policy_std"].append(std_pi.mean())

        # Temperature alpha: SAC's loss -log(alpha) * (log pi + target entropy), its gradient in closed form
        if model.ent_coef_optimizer is not None and model.log_ent_coef is not None:
            ent_coef = th.exp(model.log_ent_coef)
            entropy_error = log_prob + model.target_entropy
            stats["ent_coef_loss"].append(-(model.log_ent_coef * entropy_error).mean())
            model.log_ent_coef.grad = -entropy_error.mean().reshape(model.log_ent_coef.shape)
            model.ent_coef_optimizer.step()
        else:
            ent_coef = model.ent_coef_tensor
        stats["ent_coef"].append(ent_coef)
        alpha_prime = ent_coef * alpha_prime_factor
        stats["alpha_prime"].append(alpha_prime)

        # Eq. (17): the entropy term of the target uses alpha', not alpha
        _, next_q_values = self._critic_forward(model.critic_target, th.cat([next_obs, actions[batch_size:]], dim=1), "target")
        next_q_values = next_q_values.min(dim=0).values - alpha_prime * next_log_prob
        target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

        # Eq. (18), summed over the critics: dL/dQ_i = (Q_i - y) / batch
        q_input = th.cat([obs, replay_data.actions], dim=1)
        critic_activations, current_q_values = self._critic_forward(critic, q_input, "critic")
        td_errors = current_q_values - target_q_values
        stats["critic_loss"].append(0.5 * td_errors.square().mean(dim=(1, 2)).sum())
        self._critic_backward(critic, q_input, critic_activations, td_errors / batch_size, weight_grads=True)
        critic.optimizer.step()

        # a_2..a_K ~ pi(.|s), then one critic pass over a_1..a_K with the updated, frozen critic
        n_extra = n_ratio_samples - 1
        gaussian_extra = mean_pi + th.empty(n_extra, *mean_pi.shape, dtype=mean.dtype, device=mean.device).normal_() * std_pi
        actions_all = th.cat([actions[:batch_size], th.tanh(gaussian_extra).reshape(-1, actions.shape[1])])
        q_input_pi = th.cat([obs.repeat(n_ratio_samples, 1), actions_all], dim=1)
        pi_activations, q_values_pi = self._critic_forward(critic, q_input_pi, "pi")
        min_q, argmin_q = q_values_pi.min(dim=0)
        min_qf_pi = min_q[:batch_size]
        stats["q_mean"].append(min_qf_pi.mean())
        ratio, clip_fraction = None, None
        if n_extra > 0:
            log_prob_extra = squashed_log_prob(Normal(mean_pi, std_pi, validate_args=False), gaussian_extra)
            ratio, clip_fraction = model._importance_ratio(
                th.cat([log_prob.reshape(1, -1), log_prob_extra]), min_q.reshape(n_ratio_samples, batch_size), ent_coef
            )
        log_prob_weight = model._log_prob_weight(ent_coef, ratio, clip_fraction, stats)
        # Eq. (15)/(16), multiplied through by alpha: mean(alpha (1 - beta w) log pi(a_1|s) - Qmin(s, a_1))
        stats["actor_loss"].append((log_prob_weight * log_prob - min_qf_pi).mean())

        # dL/dQ_i(s, a_1) = -1/batch for the critic that attains the min, 0 for the others
        grad_q = th.zeros_like(q_values_pi[:, :batch_size]).scatter_(0, argmin_q[None, :batch_size], -1.0 / batch_size)
        grad_first = self._critic_backward(
            critic, q_input_pi, [a[:, :batch_size] for a in pi_activations], grad_q, weight_grads=False
        )
        first_weight = critic.q_networks[0].weight
        grad_actions = th.bmm(grad_first, first_weight[:, -actions.shape[1] :].transpose(1, 2)).sum(dim=0)
        # d log pi / du of the tanh correction -sum log(1 - tanh(u)^2 + eps); the Gaussian density's terms
        # cancel under the reparameterisation u = mean + std * noise except d/dlog_std = -1.
        grad_log_prob = log_prob_weight / batch_size
        squash_slope = 1 - actions[:batch_size].square()
        grad_u = grad_actions * squash_slope + grad_log_prob * (
            2 * actions[:batch_size] * squash_slope / (squash_slope + TANH_EPSILON)
        )
        log_std_pi = log_std_raw[:batch_size]
        in_clamp_range = (log_std_pi >= LOG_STD_MIN) & (log_std_pi <= LOG_STD_MAX)
        grad_log_std = (grad_u * noise[:batch_size] * std_pi - grad_log_prob) * in_clamp_range
        self._actor_backward(actor, [a[:batch_size] for a in activations], head_weight, grad_u, grad_log_std)
        actor.optimizer.step()
