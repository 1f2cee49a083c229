"""Behaviour cloning: regress the policy's mean on demonstrated actions (DAPG's warm start).

mjrl's warm start: mean squared error between mu(s) and the demo action, Adam
(lr 1e-3), minibatches of 32, 5 epochs. The log std is not trained (MSE does not
see it). By default it stays where the policy put it (``init_log_std``, -0.5, the
paper's setting); mjrl's BC instead sets it to the log of the demo actions' std per
dimension, which ``BCArgs.log_std = "demos"`` does. mjrl's BC also sets the policy's
output shift / scale to the demo actions' mean / std (its ``set_transformations``;
the input side, observations normalized by the demo mean / std, every DAPG run here
has): ``BCArgs.transforms`` does (the policy must have been built with
``action_transform``, which the runner does from this field).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from manyhands.errors import UserError
from manyhands.learn.policies import MIN_LOG_STD, GaussianMLPPolicy


@dataclass
class BCArgs:
    """Hyper-parameters of behaviour cloning."""

    epochs: int = 5
    """passes over the demonstrations"""
    batch_size: int = 32
    """minibatch size"""
    lr: float = 1e-3
    """Adam learning rate"""
    log_std: Literal["init", "demos"] = "init"
    """the policy's log std after the warm start: init keeps --init-log-std (the paper's fixed -0.5); \
demos sets it to the log of the demo actions' std per dimension (mjrl's BC)"""

    transforms: bool = False
    """scale and shift the policy's output by the demo actions' std and mean (mjrl's set_transformations)"""

    def __post_init__(self) -> None:
        if not isinstance(self.transforms, bool):
            raise UserError(f"transforms must be true or false, got {self.transforms!r}")
        if self.epochs < 0 or self.batch_size < 1 or self.lr <= 0:
            raise UserError("epochs must be >= 0, batch_size >= 1 and lr > 0")
        if self.log_std not in ("init", "demos"):
            raise UserError(f"log_std must be init or demos, got {self.log_std!r}")


def behaviour_clone(policy: GaussianMLPPolicy, obs: np.ndarray, actions: np.ndarray, args: BCArgs,
                    seed: int = 0) -> list[float]:
    """Fit the policy mean to (obs, actions) in place; returns the mean loss of each epoch."""
    if args.log_std == "demos":
        # Floored like every update's log std: a constant action dimension must not give log 0.
        spread = np.log(np.maximum(np.asarray(actions, dtype=np.float64).std(0), np.exp(MIN_LOG_STD)))
        with torch.no_grad():
            policy.log_std.copy_(torch.as_tensor(spread, dtype=torch.float32))
    if args.transforms:
        policy.set_action_transform(actions)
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
