"""Policy and value networks of the policy-gradient algorithms (mjrl's sizes).

* :class:`ObsNormalizer` -- a fixed affine map of the observations (mean / std),
  fitted once (on the demonstrations, or on the first batch of samples) and then
  frozen, so that the policy stays one function of the state during training;
* :class:`GaussianMLPPolicy` -- tanh MLP (32, 32) for the action mean and a
  state-independent log std per action dimension;
* :class:`ValueMLP` -- tanh MLP (32, 32) on the normalized observation plus the
  time step, fitted to discounted returns (mjrl's baseline also sees time: our
  episodes end by a time limit, so the value depends on the time left); with
  ``features="mjrl"`` on mjrl's baseline features instead (:func:`value_features`).

Rollout workers never import torch: :func:`policy_arrays` exports the weights as
NumPy arrays and :func:`manyhands.learn.sampler.numpy_mean_action` evaluates the
mean with them, which keeps worker processes small and fast to start.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

# mjrl's DAPG configs start from a narrow exploration noise (std ~0.6) and never
# let the std collapse below exp(-3) ~ 0.05 (its min_log_std).
INIT_LOG_STD = -0.5
MIN_LOG_STD = -3.0
# Floor of the normalizer's std (1 cm / 0.01 rad in SI units): an entry that barely moves in the
# demos (a fixed target height) must not turn the policy's small deviations into huge inputs.
STD_FLOOR = 1e-2


class ObsNormalizer(nn.Module):
    """Affine observation normalization ``(obs - mean) / std`` with frozen statistics."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("std", torch.ones(obs_dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def fit(self, obs: np.ndarray | torch.Tensor) -> None:
        """Set the statistics from a batch of observations (std floored at STD_FLOOR)."""
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        self.mean.copy_(obs_t.mean(0))
        self.std.copy_(obs_t.std(0, unbiased=False).clamp_min(STD_FLOOR))
        self.fitted.fill_(True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalize (clipped to +-10 std so one odd state cannot saturate the network)."""
        return ((obs - self.mean) / self.std).clamp(-10.0, 10.0)


def _mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, out_scale: float) -> nn.Sequential:
    """Tanh MLP; the last layer starts small (so the first policy is near its mean-zero prior)."""
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [nn.Linear(last, width), nn.Tanh()]
        last = width
    head = nn.Linear(last, out_dim)
    with torch.no_grad():
        head.weight.mul_(out_scale)
        head.bias.zero_()
    layers.append(head)
    return nn.Sequential(*layers)


class GaussianMLPPolicy(nn.Module):
    """pi(a|s) = N(mu(s), diag(exp(log_std))^2) with mu a tanh MLP and a state-independent log std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (32, 32),
                 init_log_std: float = INIT_LOG_STD, action_transform: bool = False) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.normalizer = ObsNormalizer(obs_dim)
        self.mean_net = _mlp(obs_dim, self.hidden, act_dim, out_scale=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.action_transform = action_transform
        if action_transform:
            # mjrl's out_shift / out_scale: mu(s) = net(s) * act_scale + act_shift (set by BC from the demos).
            self.register_buffer("act_shift", torch.zeros(act_dim))
            self.register_buffer("act_scale", torch.ones(act_dim))

    def set_action_transform(self, actions: np.ndarray) -> None:
        """Set the output shift / scale to the mean / std of ``actions`` (mjrl's set_transformations)."""
        if not self.action_transform:
            raise ValueError("this policy was built without an action transform")
        act = torch.as_tensor(np.asarray(actions, dtype=np.float64))
        self.act_shift.copy_(act.mean(0).float())
        self.act_scale.copy_(act.std(0, unbiased=False).clamp_min(1e-6).float())

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The action mean mu(s)."""
        out = self.mean_net(self.normalizer(obs))
        return out * self.act_scale + self.act_shift if self.action_transform else out

    def clamped_log_std(self) -> torch.Tensor:
        """The log std (kept >= MIN_LOG_STD by :meth:`floor_log_std_` after every update)."""
        return self.log_std

    def floor_log_std_(self) -> None:
        """Floor the log std in place (a clamp inside the graph would zero its gradient)."""
        with torch.no_grad():
            self.log_std.clamp_(min=MIN_LOG_STD)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) per sample."""
        return self.log_prob_of_mean(self.mean(obs), self.clamped_log_std(), actions)

    def log_prob_of_mean(self, mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log N(a; mean, exp(log_std)^2) per sample (:meth:`log_prob` with the mean already computed)."""
        z = (actions - mean) / log_std.exp()
        return -0.5 * (z**2).sum(-1) - log_std.sum() - 0.5 * self.act_dim * math.log(2 * math.pi)

    def kl_from(self, obs: torch.Tensor, old_mean: torch.Tensor, old_log_std: torch.Tensor) -> torch.Tensor:
        """Mean KL(pi_old || pi_theta) over ``obs`` (closed form for diagonal Gaussians)."""
        return self.kl_of_mean(self.mean(obs), self.clamped_log_std(), old_mean, old_log_std)

    @staticmethod
    def kl_of_mean(mean: torch.Tensor, log_std: torch.Tensor, old_mean: torch.Tensor,
                   old_log_std: torch.Tensor) -> torch.Tensor:
        """:meth:`kl_from` with the new mean already computed."""
        var, old_var = (2 * log_std).exp(), (2 * old_log_std).exp()
        kl = log_std - old_log_std + (old_var + (old_mean - mean) ** 2) / (2 * var) - 0.5
        return kl.sum(-1).mean()


VALUE_FEATURES = ("normalized", "mjrl")
MJRL_TIME_POWERS = 4  # mjrl's baseline sees (t / 1000)^1..4


def value_features(kind: str, normalized_obs: torch.Tensor, obs: torch.Tensor, steps: torch.Tensor,
                   horizon: int) -> torch.Tensor:
    """The value net's input: normalized obs and t / horizon, or (mjrl) clip(obs, -10, 10) / 10 and (t / 1000)^1..4."""
    if kind == "mjrl":
        frac = steps / 1000.0
        return torch.cat([obs.clamp(-10.0, 10.0) / 10.0, *(frac.unsqueeze(-1) ** k
                                                             for k in range(1, MJRL_TIME_POWERS + 1))], -1)
    return torch.cat([normalized_obs, (steps / horizon).unsqueeze(-1)], -1)


class ValueMLP(nn.Module):
    """V(s, t): tanh MLP (32, 32) on the normalized observation and the time fraction t / horizon (or mjrl's features)."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (32, 32), features: str = "normalized") -> None:
        super().__init__()
        if features not in VALUE_FEATURES:
            raise ValueError(f"features must be one of {VALUE_FEATURES}, got {features!r}")
        self.obs_dim, self.hidden, self.features = obs_dim, tuple(hidden), features
        self.normalizer = ObsNormalizer(obs_dim)
        extra = MJRL_TIME_POWERS if features == "mjrl" else 1
        self.net = _mlp(obs_dim + extra, self.hidden, 1, out_scale=1.0)
        # Returns are rescaled to O(1) for the fit; the scale is part of the state.
        self.register_buffer("return_scale", torch.ones(()))
        self.register_buffer("scale_fitted", torch.zeros((), dtype=torch.bool))

    def inputs(self, obs: torch.Tensor, steps: torch.Tensor, horizon: int) -> torch.Tensor:
        """The network's input for states ``obs`` at time steps ``steps`` (float) of a ``horizon``-step episode."""
        normalized = self.normalizer(obs) if self.features == "normalized" else obs
        return value_features(self.features, normalized, obs, steps, horizon)

    def forward(self, obs: torch.Tensor, steps: torch.Tensor, horizon: int) -> torch.Tensor:
        """Predicted discounted return of each state."""
        return self.net(self.inputs(obs, steps, horizon)).squeeze(-1) * self.return_scale


def flat_params(module: nn.Module) -> torch.Tensor:
    """All trainable parameters as one vector."""
    return torch.cat([p.detach().reshape(-1) for p in module.parameters() if p.requires_grad])


def set_flat_params(module: nn.Module, flat: torch.Tensor) -> None:
    """Write a vector made by :func:`flat_params` back into the parameters."""
    offset = 0
    with torch.no_grad():
        for p in module.parameters():
            if not p.requires_grad:
                continue
            n = p.numel()
            p.copy_(flat[offset:offset + n].view_as(p))
            offset += n


def policy_arrays(policy: GaussianMLPPolicy) -> dict[str, np.ndarray]:
    """The policy as plain float64 NumPy arrays, for torch-free rollout workers."""
    arrays = {"obs_mean": policy.normalizer.mean, "obs_std": policy.normalizer.std,
              "log_std": policy.clamped_log_std()}
    if policy.action_transform:
        arrays.update(act_shift=policy.act_shift, act_scale=policy.act_scale)
    linears = [m for m in policy.mean_net if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        arrays[f"w{i}"], arrays[f"b{i}"] = layer.weight, layer.bias
    return {k: v.detach().cpu().numpy().astype(np.float64) for k, v in arrays.items()}
