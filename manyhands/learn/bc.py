"""Behaviour cloning: regress the policy's mean on demonstrated actions (DAPG's warm start).

mjrl's warm start: mean squared error between mu(s) and the demo action, Adam
(lr 1e-3), minibatches of 32, 5 epochs. The log std is not trained here (MSE does
not see it), so exploration noise starts where the policy put it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from manyhands.errors import UserError
from manyhands.learn.policies import GaussianMLPPolicy


@dataclass
class BCArgs:
    """Hyper-parameters of behaviour cloning."""

    epochs: int = 5
    """passes over the demonstrations"""
    batch_size: int = 32
    """minibatch size"""
    lr: float = 1e-3
    """Adam learning rate"""

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1 or self.lr <= 0:
            raise UserError("epochs must be >= 0, batch_size >= 1 and lr > 0")


def behaviour_clone(policy: GaussianMLPPolicy, obs: np.ndarray, actions: np.ndarray, args: BCArgs,
                    seed: int = 0) -> list[float]:
    """Fit the policy mean to (obs, actions) in place; returns the mean loss of each epoch."""
    obs_t = torch.as_tensor(obs, dtype=torch.float32)
    act_t = torch.as_tensor(actions, dtype=torch.float32)
    params = list(policy.mean_net.parameters())
    optimizer = torch.optim.Adam(params, lr=args.lr)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    for _ in range(args.epochs):
        order = torch.randperm(obs_t.shape[0], generator=generator)
        total, count = 0.0, 0
        for start in range(0, len(order), args.batch_size):
            idx = order[start:start + args.batch_size]
            loss = ((policy.mean(obs_t[idx]) - act_t[idx]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        losses.append(total / max(count, 1))
    return losses
