"""TRPO (Schulman et al. 2015), the paper's RL baseline: NPG's direction, a KL-constrained step.

Everything but the step length is NPG's (:mod:`manyhands.learn.npg`): the
direction d = F^-1 g comes from the same conjugate gradient; the full step is
scaled so that the quadratic model of the KL equals ``max_kl``, then halved until
the exact mean KL is <= ``max_kl`` and the surrogate improves.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from manyhands.errors import UserError
from manyhands.learn.npg import NPG, NPGArgs, PolicyBatch
from manyhands.learn.policies import set_flat_params


@dataclass
class TRPOArgs(NPGArgs):
    """Hyper-parameters of TRPO (NPG's, plus the trust region)."""

    max_kl: float = 0.01
    """trust region: the mean KL(pi_old || pi_new) an update may reach"""
    backtrack_iters: int = 10
    """halvings of the step tried by the line search"""
    backtrack_ratio: float = 0.5
    """factor of each halving"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_kl <= 0 or not 0 < self.backtrack_ratio < 1:
            raise UserError("max_kl must be positive and backtrack_ratio in (0, 1)")


class TRPO(NPG):
    """NPG with TRPO's step: the largest step (by halvings) with KL <= max_kl and a better surrogate."""

    args: TRPOArgs

    def _apply_step(self, batch: PolicyBatch, old_params: torch.Tensor, grad: torch.Tensor,
                    direction: torch.Tensor, fisher: Callable[[torch.Tensor], torch.Tensor],
                    old_logp: torch.Tensor, old_logp_extra: torch.Tensor | None) -> dict[str, float]:
        """Backtracking line search along ``direction``; keeps the old policy if no step qualifies."""
        with torch.no_grad():
            old_mean = self.policy.mean(batch.obs)
            old_log_std = self.policy.clamped_log_std().clone()
            old_surr = float(self.surrogate(batch, old_logp, old_logp_extra))
        shs = float(direction.dot(fisher(direction)))
        full = (2 * self.args.max_kl / (shs + 1e-20)) ** 0.5
        for i in range(self.args.backtrack_iters):
            fraction = self.args.backtrack_ratio**i
            set_flat_params(self.policy, old_params + fraction * full * direction)
            with torch.no_grad():
                kl = float(self.policy.kl_from(batch.obs, old_mean, old_log_std))
                gain = float(self.surrogate(batch, old_logp, old_logp_extra)) - old_surr
            if kl <= self.args.max_kl and gain > 0:
                return {"step_alpha": fraction * full, "line_search_steps": float(i), "accepted": 1.0}
        set_flat_params(self.policy, old_params)
        return {"step_alpha": 0.0, "line_search_steps": float(self.args.backtrack_iters), "accepted": 0.0}
