"""Natural policy gradient (Kakade 2001; mjrl's NPG with its defaults), read top to bottom.

One iteration, given the trajectories sampled by the current policy:

1. :meth:`NPG.build_batch` -- advantages by GAE (gamma 0.995, lambda 0.97) with the
   current value function, normalized to zero mean and unit std;
2. :meth:`NPG.update_policy` -- the vanilla policy gradient g of the surrogate
   ``sum_i ratio_i A_i / N`` (plus, if the batch carries one, an extra weighted
   log-likelihood term: this is where DAPG adds its demonstrations), the natural
   direction d = F^-1 g by 10 conjugate-gradient iterations on Fisher-vector
   products (damping 1e-4), and the normalized step theta += sqrt(delta / g.d) d
   with delta = 0.05;
3. the value fit (:class:`~manyhands.learn.value_fit.ValueFit`, shared with BC, called by
   the runner after the update) -- the value MLP regressed on discounted returns.

These are mjrl's NPG and its defaults for the DAPG hand tasks; where DAPG and its
warm start follow the paper instead of mjrl's code, :class:`~manyhands.learn.dapg.DAPGArgs`
and :class:`~manyhands.learn.bc.BCArgs` say so and offer mjrl's choice as an option.

The Fisher matrix is the Hessian of the mean KL between the old and the new
policy at the old parameters, never formed. For the Gaussian MLP policy it is
known in closed form: at the old parameters the KL's terms in (mu_old - mu)
vanish, which leaves ``F = J^T diag(1/sigma^2) J / N`` over the mean's parameters
(J the Jacobian of the N means) and ``2 I`` over the log stds, with no cross
terms. :func:`mlp_fisher_operator` computes ``F v`` so, a forward-mode product
``J v`` through the tanh MLP and one reverse pass for ``J^T u`` (a third of the
time of back-propagating twice through the KL's gradient);
:meth:`NPG.kl_hessian_operator`, the Hessian of the KL by double
back-propagation, serves any other policy (and checks the closed form in the tests).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from manyhands.errors import UserError
from manyhands.learn.policies import VALUE_FEATURES, GaussianMLPPolicy, ValueMLP, flat_params, set_flat_params
from manyhands.learn.sampler import Trajectory
from manyhands.learn.value_fit import ValueFit, discounted_returns

__all__ = ["NPG", "NPGArgs", "PolicyBatch", "conjugate_gradient", "discounted_returns", "gae", "mlp_fisher_operator"]


@dataclass
class NPGArgs:
    """Hyper-parameters of NPG (mjrl's defaults for the DAPG hand tasks)."""

    gamma: float = 0.995
    """discount factor"""
    gae_lambda: float = 0.97
    """GAE lambda (bias-variance trade-off of the advantages)"""
    step_size: float = 0.05
    """NPG's normalized step delta: the update has g^T F^-1 g-normalized length sqrt(delta) (npg, dapg)"""
    cg_iters: int = 10
    """conjugate-gradient iterations for F^-1 g"""
    cg_damping: float = 1e-4
    """Tikhonov damping added to the Fisher matrix (F + damping I)"""
    fisher_subsample: int = 1
    """estimate the Fisher on every k-th state (1: all, as mjrl; OpenAI baselines' TRPO uses 5)"""
    vf_epochs: int = 2
    """passes over the batch when fitting the value function (every algorithm, bc included)"""
    vf_batch_size: int = 64
    """minibatch size of the value fit"""
    vf_lr: float = 1e-3
    """Adam learning rate of the value fit"""
    vf_weight_decay: float = 0.0
    """Adam (L2) weight decay of the value fit (mjrl's baseline: 1e-3)"""
    vf_features: Literal["normalized", "mjrl"] = "normalized"
    """the value net's input: normalized, the policy's normalized observation and t / horizon; \
mjrl, clip(obs, -10, 10) / 10 and (t / 1000)^1..4 (mjrl's MLPBaseline)"""

    def __post_init__(self) -> None:
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise UserError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got {self.gamma}, {self.gae_lambda}")
        if self.step_size <= 0 or self.cg_iters < 1 or self.cg_damping < 0 or self.fisher_subsample < 1:
            raise UserError("step_size, cg_iters and fisher_subsample must be positive, cg_damping non-negative")
        if self.vf_epochs < 0 or self.vf_batch_size < 1 or self.vf_lr <= 0 or self.vf_weight_decay < 0:
            raise UserError("vf_epochs must be >= 0, vf_batch_size >= 1, vf_lr > 0 and vf_weight_decay >= 0")
        if self.vf_features not in VALUE_FEATURES:
            raise UserError(f"vf_features must be one of {', '.join(VALUE_FEATURES)}, got {self.vf_features!r}")


@dataclass
class PolicyBatch:
    """What one policy update needs: on-policy samples, and an optional extra weighted term."""

    obs: torch.Tensor
    """(N, obs_dim) states visited by the current policy (also where the Fisher is estimated)"""
    actions: torch.Tensor
    """(N, act_dim) actions taken there"""
    advantages: torch.Tensor
    """(N,) normalized advantages"""
    extra_obs: torch.Tensor | None = None
    """(M, obs_dim) states of an extra log-likelihood term (DAPG: the demonstrations)"""
    extra_actions: torch.Tensor | None = None
    """(M, act_dim) actions of that term"""
    extra_weights: torch.Tensor | None = None
    """(M,) per-sample weights of that term (DAPG: lambda0 lambda1^k max A)"""


def gae(rewards: np.ndarray, values: np.ndarray, gamma: float, lam: float, last_value: float = 0.0) -> np.ndarray:
    """Generalized advantage estimates of one trajectory (Schulman et al. 2016).

    ``values[t]`` is V(s_t); ``last_value`` is V of the state after the last step
    (0 when the episode terminated, the value estimate when a time limit cut it).
    """
    next_values = np.append(values[1:], last_value)
    deltas = rewards + gamma * next_values - values
    return discounted_returns(deltas, gamma * lam)


def conjugate_gradient(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int,
                       residual_tol: float = 1e-10) -> torch.Tensor:
    """Approximately solve A x = b for a symmetric positive definite A given only x -> A x."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r.dot(r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        ap = matvec(p)
        alpha = rr / p.dot(ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = r.dot(r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def mlp_fisher_operator(policy: GaussianMLPPolicy, obs: torch.Tensor,
                        damping: float) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """v -> (F + damping I) v in closed form for a Gaussian policy whose mean is a Linear / Tanh chain; else None.

    ``F = J^T diag(1/sigma^2) J / N`` on the mean's parameters (J: the Jacobian
    of the N means ``mu(obs)``, through the output scale of an action transform)
    and ``2 I`` on the log stds: the Hessian of the mean KL(pi_old || pi) at the
    old parameters. Each product is a forward-mode pass for ``J v`` and a reverse
    pass for ``J^T u`` over activations computed once, here. None when the policy
    is not of that form (another module in the mean, a clamped log std, other
    trainable parameters): the caller then takes the KL's Hessian.
    """
    net = getattr(policy, "mean_net", None)
    if not isinstance(policy, GaussianMLPPolicy) or not isinstance(net, nn.Sequential):
        return None
    modules = list(net)
    if not all(isinstance(mod, (nn.Linear, nn.Tanh)) for mod in modules) or policy.clamped_log_std() is not policy.log_std:
        return None
    params = [p for p in policy.parameters() if p.requires_grad]
    linear = [mod for mod in modules if isinstance(mod, nn.Linear)]
    known = {id(policy.log_std)} | {id(t) for mod in linear for t in (mod.weight, mod.bias) if t is not None}
    if not all(id(p) in known for p in params):
        return None
    slot = {id(p): k for k, p in enumerate(params)}
    sizes = [p.numel() for p in params]
    with torch.no_grad():
        # The activations: each Linear's input, each Tanh's derivative 1 - y^2.
        x = policy.normalizer(obs)
        chain: list[tuple[nn.Module, torch.Tensor]] = []
        for mod in modules:
            y = mod(x)
            chain.append((mod, x if isinstance(mod, nn.Linear) else 1.0 - y * y))
            x = y
        # Output weight of J^T diag(.) J / N: 1 / sigma^2, times the output scale squared (mu = net * scale + shift).
        weight = torch.exp(-2.0 * policy.log_std) / x.shape[0]
        if policy.action_transform:
            weight = weight * policy.act_scale * policy.act_scale
    ls_slot = slot.get(id(policy.log_std))

    def product(vector: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            pieces = [piece.view_as(p) for piece, p in zip(vector.split(sizes), params)]

            def tangent(t: torch.Tensor | None) -> torch.Tensor | None:
                k = None if t is None else slot.get(id(t))
                return None if k is None else pieces[k]

            # J v: forward mode through the chain (the input has no tangent); addmm fuses each bias.
            d = None
            for mod, saved in chain:
                if isinstance(mod, nn.Tanh):
                    if d is not None:
                        d.mul_(saved)
                    continue
                dw, db = tangent(mod.weight), tangent(mod.bias)
                z = None
                if dw is not None:
                    z = saved @ dw.T if db is None else torch.addmm(db, saved, dw.T)
                elif db is not None:
                    z = db.expand(saved.shape[0], -1).clone()
                if d is not None:
                    z = d @ mod.weight.T if z is None else z.addmm_(d, mod.weight.T)
                d = z
            out = [torch.zeros_like(p) for p in params]
            if d is not None:
                # J^T u, u = diag(weight) J v: reverse mode through the same chain.
                g = d.mul_(weight)
                first = next(k for k, (mod, _) in enumerate(chain) if isinstance(mod, nn.Linear))
                for k in range(len(chain) - 1, first - 1, -1):
                    mod, saved = chain[k]
                    if isinstance(mod, nn.Tanh):
                        g = g * saved
                        continue
                    if id(mod.weight) in slot:
                        out[slot[id(mod.weight)]] = g.T @ saved
                    if mod.bias is not None and id(mod.bias) in slot:
                        out[slot[id(mod.bias)]] = g.sum(0)
                    if k > first:
                        g = g @ mod.weight
            if ls_slot is not None:
                out[ls_slot] = 2.0 * pieces[ls_slot]
            return torch.cat([o.reshape(-1) for o in out]) + damping * vector

    return product


class NPG:
    """Natural policy gradient on a Gaussian MLP policy with a learned value baseline."""

    def __init__(self, policy: GaussianMLPPolicy, value: ValueMLP, args: NPGArgs, horizon: int, seed: int = 0) -> None:
        self.policy, self.args = policy, args
        self.value_fit = ValueFit(value, horizon, args.gamma, args.vf_epochs, args.vf_batch_size, args.vf_lr, seed,
                                  args.vf_weight_decay)

    # ---- 1. the batch -------------------------------------------------------

    def build_batch(self, paths: Sequence[Trajectory], iteration: int) -> PolicyBatch:
        """On-policy samples with normalized GAE advantages (``iteration`` is unused by NPG)."""
        advantages = [gae(traj.rewards, values, self.args.gamma, self.args.gae_lambda, last)
                      for traj, (values, last) in zip(paths, self.value_fit.predict_all(paths))]
        adv = np.concatenate(advantages)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        return PolicyBatch(
            obs=torch.as_tensor(np.concatenate([p.obs for p in paths]), dtype=torch.float32),
            actions=torch.as_tensor(np.concatenate([p.actions for p in paths]), dtype=torch.float32),
            advantages=torch.as_tensor(adv, dtype=torch.float32),
        )

    # ---- 2. the policy update ----------------------------------------------
    def surrogate(self, batch: PolicyBatch, old_logp: torch.Tensor, old_logp_extra: torch.Tensor | None) -> torch.Tensor:
        """sum_i ratio_i A_i / N (+ sum_j ratio_j w_j / N): its gradient at theta_old is g (or g_aug)."""
        extra_mean = None if batch.extra_obs is None else self.policy.mean(batch.extra_obs)
        return self._surrogate_of(batch, self.policy.mean(batch.obs), extra_mean, old_logp, old_logp_extra)

    def _surrogate_of(self, batch: PolicyBatch, mean: torch.Tensor, extra_mean: torch.Tensor | None,
                      old_logp: torch.Tensor, old_logp_extra: torch.Tensor | None) -> torch.Tensor:
        """:meth:`surrogate` given the policy's means on the batch (and on the extra term's states)."""
        n = batch.obs.shape[0]
        log_std = self.policy.clamped_log_std()
        ratio = (self.policy.log_prob_of_mean(mean, log_std, batch.actions) - old_logp).exp()
        value = (ratio * batch.advantages).sum() / n
        if batch.extra_obs is not None:
            # Kept as a separate term so that zero weights leave the gradient bit-identical.
            logp_extra = self.policy.log_prob_of_mean(extra_mean, log_std, batch.extra_actions)
            value = value + ((logp_extra - old_logp_extra).exp() * batch.extra_weights).sum() / n
        return value

    def fisher_operator(self, obs: torch.Tensor, mean: torch.Tensor | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        """v -> (F + damping I) v, F the Hessian of the mean KL(pi_old || pi) at the current parameters.

        In closed form (:func:`mlp_fisher_operator`) for the Gaussian MLP policy, else
        :meth:`kl_hessian_operator` (``mean``: the policy's mean on ``obs`` with its
        graph, which that one can reuse). The states are every ``fisher_subsample``-th of ``obs``.
        """
        k = self.args.fisher_subsample
        closed = mlp_fisher_operator(self.policy, obs[::k] if k != 1 else obs, self.args.cg_damping)
        return closed if closed is not None else self.kl_hessian_operator(obs, mean)

    def kl_hessian_operator(self, obs: torch.Tensor,
                            mean: torch.Tensor | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        """:meth:`fisher_operator` by double back-propagation through the KL, for any policy.

        The KL's gradient graph is built once; each product is then one backward
        pass through it. ``mean``: the policy's mean on ``obs`` with its graph, when
        the caller has it (with ``fisher_subsample`` 1), which saves a forward pass.
        """
        params = [p for p in self.policy.parameters() if p.requires_grad]
        log_std = self.policy.clamped_log_std()
        if mean is None or self.args.fisher_subsample != 1:
            mean = self.policy.mean(obs[:: self.args.fisher_subsample])
        old_mean, old_log_std = mean.detach(), log_std.detach().clone()
        kl = self.policy.kl_of_mean(mean, log_std, old_mean, old_log_std)
        flat = torch.cat([g.reshape(-1) for g in torch.autograd.grad(kl, params, create_graph=True)])

        def product(vector: torch.Tensor) -> torch.Tensor:
            hvp = torch.autograd.grad(flat.dot(vector), params, retain_graph=True)
            return torch.cat([h.reshape(-1) for h in hvp]) + self.args.cg_damping * vector

        return product

    def fisher_vector_product(self, obs: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        """(F + damping I) v for a single vector (see :meth:`fisher_operator`)."""
        return self.fisher_operator(obs)(vector)

    def update_policy(self, batch: PolicyBatch) -> dict[str, float]:
        """One natural-gradient step on ``batch``; returns diagnostics (surrogate gain, KL, step)."""
        params = [p for p in self.policy.parameters() if p.requires_grad]
        # One forward pass (with its graph) gives the old policy's numbers, the gradient and the Fisher's graph.
        mean = self.policy.mean(batch.obs)
        extra_mean = None if batch.extra_obs is None else self.policy.mean(batch.extra_obs)
        old_log_std = self.policy.clamped_log_std().detach().clone()
        old_mean = mean.detach()
        old_logp = self.policy.log_prob_of_mean(old_mean, old_log_std, batch.actions)
        old_logp_extra = (None if extra_mean is None
                          else self.policy.log_prob_of_mean(extra_mean.detach(), old_log_std, batch.extra_actions))
        surr = self._surrogate_of(batch, mean, extra_mean, old_logp, old_logp_extra)
        k = self.args.fisher_subsample
        fisher = mlp_fisher_operator(self.policy, batch.obs[::k] if k != 1 else batch.obs, self.args.cg_damping)
        # Only the KL's Hessian reuses the forward pass's graph (and so needs it kept).
        reuse = fisher is None and k == 1
        grad = torch.cat([g.reshape(-1) for g in torch.autograd.grad(surr, params, retain_graph=reuse)])
        if fisher is None:
            fisher = self.kl_hessian_operator(batch.obs, mean if reuse else None)
        direction = conjugate_gradient(fisher, grad, self.args.cg_iters)
        old_params = flat_params(self.policy)
        stats = self._apply_step(batch, old_params, grad, direction, fisher, old_logp, old_logp_extra)
        self.policy.floor_log_std_()
        with torch.no_grad():
            new_mean = self.policy.mean(batch.obs)
            new_extra = None if batch.extra_obs is None else self.policy.mean(batch.extra_obs)
            stats["kl"] = float(self.policy.kl_of_mean(new_mean, self.policy.clamped_log_std(), old_mean,
                                                       old_log_std))
            stats["surrogate_gain"] = float(self._surrogate_of(batch, new_mean, new_extra, old_logp, old_logp_extra)
                                            - surr.detach())
        stats["grad_norm"] = float(grad.norm())
        return stats

    def _apply_step(self, batch: PolicyBatch, old_params: torch.Tensor, grad: torch.Tensor,
                    direction: torch.Tensor, fisher: Callable[[torch.Tensor], torch.Tensor],
                    old_logp: torch.Tensor, old_logp_extra: torch.Tensor | None) -> dict[str, float]:
        """NPG's normalized step: alpha = sqrt(delta / g.F^-1 g) (TRPO replaces this)."""
        alpha = float(torch.sqrt(self.args.step_size / (grad.dot(direction).abs() + 1e-20)))
        set_flat_params(self.policy, old_params + alpha * direction)
        return {"step_alpha": alpha}
