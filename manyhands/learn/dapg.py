"""DAPG (Rajeswaran et al. 2018), the paper's imitation algorithm: NPG on an augmented batch.

The paper's gradient is

    g_aug = sum_{(s,a) ~ pi} grad log pi(a|s) A(s,a)
          + sum_{(s,a) ~ demos} grad log pi(a|s) lambda0 lambda1^k max_{(s',a') ~ pi} A(s',a')

at iteration k. The ``max A`` factor is the paper's; mjrl's DAPG code leaves it out
(its demo term weighs ``lambda0 lambda1^k`` against advantages normalized to unit
std). ``DAPGArgs.demo_weight`` picks one: ``paper`` (the default) or ``mjrl``.

mjrl also scales its batch differently: ``all_adv = 1e-2 * concat(adv / std(adv),
demo_weights)`` and the surrogate is the mean over on-policy and demo samples
together (here: the sum over both divided by the on-policy count N).
``DAPGArgs.surrogate = "mjrl"`` does that, by multiplying advantages and demo weights
by ``1e-2 / std(adv) * N / (N + M)`` (resp. ``1e-2 * N / (N + M)``); NPG's normalized
step makes the overall scale nearly irrelevant (it still enters CG's stopping test
and the logged surrogate gain).

DAPG changes nothing of NPG's update: :meth:`DAPG.build_batch`
adds the demonstrations as the batch's extra log-likelihood term with that
weight, and :meth:`NPG.update_policy` follows it (the Fisher matrix is still
estimated on the policy's own states). Training starts from behaviour cloning
on the same demonstrations (:mod:`manyhands.learn.bc`, done by the runner).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

from manyhands.errors import UserError
from manyhands.learn.npg import NPG, NPGArgs, PolicyBatch
from manyhands.learn.policies import GaussianMLPPolicy, ValueMLP
from manyhands.learn.sampler import Trajectory

MJRL_ADV_SCALE = 1e-2  # mjrl's DAPG: all_adv = 1e-2 * concat(adv / std(adv), demo_adv)


@dataclass
class DAPGArgs(NPGArgs):
    """Hyper-parameters of DAPG (NPG's, plus the demo weight schedule)."""

    lambda0: float = 0.1
    """initial weight of the demo term (see --demo-weight for what it multiplies)"""
    lambda1: float = 0.95
    """per-iteration decay of the demo weight (the demos fade out as RL takes over)"""
    demo_weight: Literal["paper", "mjrl"] = "paper"
    """weight of each demo sample at iteration k: paper, lambda0 lambda1^k max A (the paper's formula); \
mjrl, lambda0 lambda1^k (mjrl's code, against advantages of unit std)"""

    surrogate: Literal["paper", "mjrl"] = "paper"
    """scale of the batch: paper, advantages of unit std and demo weights as they are, summed over N on-policy \
samples; mjrl, both times 1e-2 and averaged over on-policy and demo samples together (mjrl's DAPG)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.surrogate not in ("paper", "mjrl"):
            raise UserError(f"surrogate must be paper or mjrl, got {self.surrogate!r}")
        if self.lambda0 < 0 or not 0 < self.lambda1 <= 1:
            raise UserError(f"lambda0 must be >= 0 and lambda1 in (0, 1], got {self.lambda0}, {self.lambda1}")
        if self.demo_weight not in ("paper", "mjrl"):
            raise UserError(f"demo_weight must be paper or mjrl, got {self.demo_weight!r}")


def demo_weight(args: DAPGArgs, iteration: int, advantages: torch.Tensor) -> float:
    """The weight of every demonstration sample at iteration k (see ``DAPGArgs.demo_weight``)."""
    weight = args.lambda0 * args.lambda1**iteration
    return weight * float(advantages.max()) if args.demo_weight == "paper" else weight


class DAPG(NPG):
    """NPG whose batches carry the demonstrations as an extra, decaying log-likelihood term."""

    args: DAPGArgs

    def __init__(self, policy: GaussianMLPPolicy, value: ValueMLP, args: DAPGArgs, horizon: int,
                 demo_obs: np.ndarray, demo_actions: np.ndarray, seed: int = 0) -> None:
        super().__init__(policy, value, args, horizon, seed)
        self.demo_obs = torch.as_tensor(demo_obs, dtype=torch.float32)
        self.demo_actions = torch.as_tensor(demo_actions, dtype=torch.float32)

    def build_batch(self, paths: Sequence[Trajectory], iteration: int) -> PolicyBatch:
        """NPG's batch plus the demonstrations weighted by :func:`demo_weight`."""
        batch = super().build_batch(paths, iteration)
        w = demo_weight(self.args, iteration, batch.advantages)
        advantages = batch.advantages
        if self.args.surrogate == "mjrl":
            n, m = advantages.shape[0], self.demo_obs.shape[0]
            share = MJRL_ADV_SCALE * n / (n + m)
            adv64 = advantages.double()
            advantages = (adv64 / (adv64.std(unbiased=False) + 1e-8) * share).float()
            w *= share
        return replace(batch, advantages=advantages, extra_obs=self.demo_obs, extra_actions=self.demo_actions,
                       extra_weights=torch.full((self.demo_obs.shape[0],), w, dtype=torch.float32))
