"""The learned baseline: V(s, t) regressed on discounted returns, used by NPG, TRPO, DAPG and BC alike.

:class:`ValueFit` owns the value network's Adam optimizer (it is part of a
checkpoint) and does two things: :meth:`ValueFit.predict` gives V along a
trajectory (GAE's input), :meth:`ValueFit.fit` regresses V on the returns of a
batch (mjrl's baseline: a few epochs of Adam on minibatches).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from manyhands.learn.policies import ValueMLP
from manyhands.learn.sampler import Trajectory


def discounted_returns(rewards: np.ndarray, gamma: float, bootstrap: float = 0.0) -> np.ndarray:
    """Returns-to-go sum_k gamma^k r_{t+k} (+ gamma^(T-t) bootstrap) for one trajectory."""
    out = np.empty(len(rewards), dtype=np.float64)
    running = bootstrap
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


class ValueFit:
    """A value network, its optimizer and how it is fitted (gamma, epochs, minibatch size, learning rate)."""

    def __init__(self, value: ValueMLP, horizon: int, gamma: float, epochs: int, batch_size: int, lr: float,
                 seed: int = 0) -> None:
        self.value, self.horizon, self.gamma = value, horizon, gamma
        self.epochs, self.batch_size, self.seed = epochs, batch_size, seed
        self.optimizer = torch.optim.Adam(value.parameters(), lr=lr)

    def predict(self, traj: Trajectory) -> tuple[np.ndarray, float]:
        """V(s_t) along a trajectory, and the bootstrap value after its last step (0 if it terminated)."""
        obs = torch.as_tensor(np.vstack([traj.obs, traj.last_obs[None]]), dtype=torch.float32)
        t = torch.arange(len(traj.obs) + 1, dtype=torch.float32) / self.horizon
        with torch.no_grad():
            v = self.value(obs, t).double().numpy()
        return v[:-1], (0.0 if traj.terminated else float(v[-1]))

    def fit(self, paths: Sequence[Trajectory], iteration: int) -> float:
        """Regress V on discounted returns (Adam, minibatches); returns the mean squared error after."""
        obs = torch.as_tensor(np.concatenate([p.obs for p in paths]), dtype=torch.float32)
        t = torch.as_tensor(np.concatenate([np.arange(len(p.obs)) for p in paths]), dtype=torch.float32) / self.horizon
        ret = torch.as_tensor(np.concatenate([discounted_returns(p.rewards, self.gamma) for p in paths]),
                              dtype=torch.float32)
        if not bool(self.value.scale_fitted):
            # Fit the output scale once: targets of O(1) whatever the task's reward scale.
            self.value.return_scale.fill_(float(ret.abs().mean().clamp_min(1e-3)))
            self.value.scale_fitted.fill_(True)
        # The minibatch order depends only on (seed, iteration): a resumed run repeats it.
        generator = torch.Generator().manual_seed(self.seed * 100_003 + iteration)
        n = obs.shape[0]
        for _ in range(self.epochs):
            order = torch.randperm(n, generator=generator)
            for start in range(0, n, self.batch_size):
                idx = order[start:start + self.batch_size]
                pred = self.value(obs[idx], t[idx])
                loss = (((pred - ret[idx]) / self.value.return_scale) ** 2).mean()
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
        with torch.no_grad():
            return float(((self.value(obs, t) - ret) ** 2).mean())
