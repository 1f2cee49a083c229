"""The learned baseline: V(s, t) regressed on discounted returns, used by NPG, TRPO, DAPG and BC alike.

:class:`ValueFit` owns the value network's Adam optimizer (it is part of a
checkpoint) and does two things: :meth:`ValueFit.predict` gives V along a
trajectory (GAE's input), :meth:`ValueFit.fit` regresses V on the returns of a
batch (mjrl's baseline: a few epochs of Adam on minibatches, optionally with
weight decay, ``torch.optim.Adam``'s L2 form, as mjrl's ``MLPBaseline`` uses).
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
    """A value network, its optimizer and how it is fitted (gamma, epochs, minibatch size, learning rate).

    The fit runs in NumPy (float32, gradients by hand, the Adam of ``torch.optim.Adam``
    step for step): its ~1,500 minibatches of 64 rows per iteration are so small that
    torch's per-call overhead was ~10x the arithmetic. The torch optimizer still holds
    Adam's state (moments and step count), so checkpoints keep their format.
    """

    def __init__(self, value: ValueMLP, horizon: int, gamma: float, epochs: int, batch_size: int, lr: float,
                 seed: int = 0, weight_decay: float = 0.0) -> None:
        self.value, self.horizon, self.gamma = value, horizon, gamma
        self.epochs, self.batch_size, self.seed = epochs, batch_size, seed
        self.optimizer = torch.optim.Adam(value.parameters(), lr=lr, weight_decay=weight_decay)

    def predict(self, traj: Trajectory) -> tuple[np.ndarray, float]:
        """V(s_t) along a trajectory, and the bootstrap value after its last step (0 if it terminated)."""
        return self.predict_all([traj])[0]

    def predict_all(self, paths: Sequence[Trajectory]) -> list[tuple[np.ndarray, float]]:
        """:meth:`predict` of every trajectory, in one evaluation of the network."""
        obs = torch.as_tensor(np.concatenate([np.vstack([p.obs, p.last_obs[None]]) for p in paths]),
                              dtype=torch.float32)
        t = torch.as_tensor(np.concatenate([np.arange(len(p.obs) + 1) for p in paths]), dtype=torch.float32)
        with torch.no_grad():
            v = self.value(obs, t, self.horizon).double().numpy()
        out, start = [], 0
        for p in paths:
            stop = start + len(p.obs) + 1
            out.append((v[start:stop - 1], 0.0 if p.terminated else float(v[stop - 1])))
            start = stop
        return out

    def fit(self, paths: Sequence[Trajectory], iteration: int) -> float:
        """Regress V on discounted returns (Adam, minibatches); returns the mean squared error after."""
        obs = torch.as_tensor(np.concatenate([p.obs for p in paths]), dtype=torch.float32)
        t = torch.as_tensor(np.concatenate([np.arange(len(p.obs)) for p in paths]), dtype=torch.float32)
        ret = torch.as_tensor(np.concatenate([discounted_returns(p.rewards, self.gamma) for p in paths]),
                              dtype=torch.float32)
        if not bool(self.value.scale_fitted):
            # Fit the output scale once: targets of O(1) whatever the task's reward scale.
            self.value.return_scale.fill_(float(ret.abs().mean().clamp_min(1e-3)))
            self.value.scale_fitted.fill_(True)
        with torch.no_grad():
            # The network's input is fixed during the fit (a frozen normalizer): built once, not per minibatch.
            x_all = self.value.inputs(obs, t, self.horizon).numpy()
            # mean(((V - ret) / scale)^2) with V = net * scale is mean((net - ret / scale)^2).
            target_all = (ret / self.value.return_scale).numpy()
        # The minibatch order depends only on (seed, iteration): a resumed run repeats it.
        generator = torch.Generator().manual_seed(self.seed * 100_003 + iteration)
        n = x_all.shape[0]
        orders = [torch.randperm(n, generator=generator).numpy() for _ in range(self.epochs)]
        adam = _NumpyAdam(self.optimizer)
        for order in orders:
            for start in range(0, n, self.batch_size):
                idx = order[start:start + self.batch_size]
                adam.step(_mse_gradients(adam.layers, x_all[idx], target_all[idx], adam.grad_views))
        adam.store()
        with torch.no_grad():
            return float(((self.value(obs, t, self.horizon) - ret) ** 2).mean())


class _NumpyAdam:
    """``torch.optim.Adam``'s update (L2 weight decay, no amsgrad) on a flat float32 copy of its parameters."""

    def __init__(self, optimizer: torch.optim.Adam) -> None:
        group = optimizer.param_groups[0]
        if len(optimizer.param_groups) != 1 or group["amsgrad"] or group["maximize"]:
            raise ValueError("only plain Adam on one parameter group is supported")
        self.weight_decay = float(group["weight_decay"])
        self.optimizer, self.params = optimizer, list(group["params"])
        self.lr, (self.beta1, self.beta2), self.eps = float(group["lr"]), group["betas"], float(group["eps"])
        sizes = [p.numel() for p in self.params]
        self.flat = np.concatenate([p.detach().numpy().ravel() for p in self.params]).astype(np.float32)
        self.grad = np.zeros_like(self.flat)
        state = [optimizer.state.get(p, {}) for p in self.params]
        self.count = int(state[0]["step"]) if state[0] else 0
        self.m = np.concatenate([s["exp_avg"].numpy().ravel() if s else np.zeros(n, np.float32)
                                 for s, n in zip(state, sizes)]).astype(np.float32)
        self.v = np.concatenate([s["exp_avg_sq"].numpy().ravel() if s else np.zeros(n, np.float32)
                                 for s, n in zip(state, sizes)]).astype(np.float32)
        bounds = np.cumsum([0, *sizes])
        views = [(self.flat[a:b].reshape(p.shape), self.grad[a:b].reshape(p.shape))
                 for a, b, p in zip(bounds[:-1], bounds[1:], self.params)]
        # (weight, bias) of each linear layer, in order: ValueMLP.net's parameters.
        self.layers = [(views[i][0], views[i + 1][0]) for i in range(0, len(views), 2)]
        self.grad_views = [(views[i][1], views[i + 1][1]) for i in range(0, len(views), 2)]
        self._tmp = np.empty_like(self.flat)

    def step(self, _: object = None) -> None:
        """One update with the gradient in ``self.grad`` (torch's formula, its operation order)."""
        self.count += 1
        b1, b2, g, tmp = self.beta1, self.beta2, self.grad, self._tmp
        if self.weight_decay:  # torch: grad = grad.add(param, alpha=weight_decay)
            np.multiply(self.flat, np.float32(self.weight_decay), out=tmp)
            g += tmp
        self.m += (g - self.m) * np.float32(1 - b1)  # torch: exp_avg.lerp_(grad, 1 - beta1)
        self.v *= np.float32(b2)
        np.multiply(g, g, out=tmp)
        tmp *= np.float32(1 - b2)
        self.v += tmp
        bias1, bias2_sqrt = 1 - b1**self.count, (1 - b2**self.count) ** 0.5
        np.sqrt(self.v, out=tmp)
        tmp /= np.float32(bias2_sqrt)
        tmp += np.float32(self.eps)
        np.divide(self.m, tmp, out=tmp)
        tmp *= np.float32(self.lr / bias1)
        self.flat -= tmp

    def store(self) -> None:
        """Write the parameters and Adam's state back into the torch modules and optimizer."""
        start = 0
        with torch.no_grad():
            for p in self.params:
                n = p.numel()
                p.copy_(torch.from_numpy(self.flat[start:start + n].reshape(p.shape)))
                self.optimizer.state[p] = {
                    "step": torch.tensor(float(self.count)),
                    "exp_avg": torch.from_numpy(self.m[start:start + n].reshape(p.shape).copy()),
                    "exp_avg_sq": torch.from_numpy(self.v[start:start + n].reshape(p.shape).copy()),
                }
                start += n


def _mse_gradients(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray, target: np.ndarray,
                   out: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Gradients of mean((net(x) - target)^2) for a tanh MLP of (weight, bias) layers, by hand, into ``out``."""
    hidden = [x]
    for w, b in layers[:-1]:
        z = hidden[-1] @ w.T
        z += b
        hidden.append(np.tanh(z, out=z))
    w, b = layers[-1]
    delta = hidden[-1] @ w.T
    delta += b
    delta -= target[:, None]
    delta *= np.float32(2.0 / x.shape[0])
    for k in range(len(layers) - 1, -1, -1):
        gw, gb = out[k]
        np.matmul(delta.T, hidden[k], out=gw)
        np.sum(delta, axis=0, out=gb)
        if k:
            h = hidden[k]
            delta = delta @ layers[k][0]
            delta *= 1.0 - h * h
