"""Policy learning: DAPG (demo-augmented NPG) and the RL baseline (TRPO), after mjrl.

Modules, one algorithm a file:

* :mod:`~manyhands.learn.policies` -- Gaussian MLP policy, value MLP, observation normalization;
* :mod:`~manyhands.learn.npg` -- natural policy gradient (GAE, conjugate gradient, normalized step);
* :mod:`~manyhands.learn.value_fit` -- the value baseline and its fit (every algorithm, BC included);
* :mod:`~manyhands.learn.trpo` -- NPG's direction with a KL line search (the paper's RL baseline);
* :mod:`~manyhands.learn.bc` -- behaviour cloning (DAPG's warm start);
* :mod:`~manyhands.learn.dapg` -- NPG on a batch augmented with the demonstrations;
* :mod:`~manyhands.learn.sampler` -- seeded rollouts in worker processes or on Ray;
* :mod:`~manyhands.learn.envs` -- picklable env specs, the Adroit v1 reward-sign fix;
* :mod:`~manyhands.learn.demos` -- demonstrations from Minari, NPZ or HDF5;
* :mod:`~manyhands.learn.config` -- a run's :class:`TrainConfig` and its ``config.json``;
* :mod:`~manyhands.learn.options` -- dataclass fields as CLI flags and as checked JSON;
* :mod:`~manyhands.learn.runner` -- the training loop, logs, checkpoints, resume;
* :mod:`~manyhands.learn.evaluate`, :mod:`~manyhands.learn.report` -- success rates, curves, Table II.

Nothing is imported here: ``torch`` loads only with the modules that need it.
"""
