"""Tests of manyhands.learn: the algorithms' maths, the sampler's reproducibility, the CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from manyhands.cli.main import main
from manyhands.learn.bc import BCArgs, behaviour_clone
from manyhands.learn.dapg import DAPG, DAPGArgs
from manyhands.learn.demos import Demos, check_spaces, load_demos, save_npz
from manyhands.learn.envs import EnvSpec
from manyhands.learn.npg import NPG, NPGArgs, PolicyBatch, conjugate_gradient, gae
from manyhands.learn.policies import GaussianMLPPolicy, ValueMLP, flat_params, policy_arrays
from manyhands.learn.sampler import LocalSampler, numpy_mean_action
from manyhands.learn.trpo import TRPO, TRPOArgs

PENDULUM = EnvSpec("Pendulum-v1", max_episode_steps=20)


def _random_batch(policy: GaussianMLPPolicy, n: int, seed: int) -> PolicyBatch:
    """A batch of random states, actions near the policy and normalized random advantages."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, policy.obs_dim, generator=g)
    actions = torch.randn(n, policy.act_dim, generator=g)
    adv = torch.randn(n, generator=g)
    return PolicyBatch(obs, actions, (adv - adv.mean()) / adv.std())


def _pendulum_demos(path: Path, episodes: int = 3, length: int = 20, seed: int = 0) -> Path:
    """Synthetic Pendulum demos (a fixed linear controller on random states) saved as NPZ."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(episodes):
        obs = rng.uniform(-1, 1, (length, 3)).astype(np.float32)
        eps.append((obs, np.clip(obs @ np.array([[-1.0], [0.5], [-0.2]]), -2, 2).astype(np.float32)))
    save_npz(path, Demos(eps))
    return path


# ---- maths ------------------------------------------------------------------
def test_bc_fits_a_known_linear_policy() -> None:
    rng = np.random.default_rng(0)
    weights = rng.uniform(-0.3, 0.3, (2, 6))
    obs = rng.standard_normal((2000, 6)).astype(np.float32)
    actions = (obs @ weights.T).astype(np.float32)
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(6, 2)
    policy.normalizer.fit(obs)
    losses = behaviour_clone(policy, obs, actions, BCArgs(epochs=20, batch_size=32, lr=1e-3), seed=0)
    assert losses[-1] < losses[0]
    with torch.no_grad():
        pred = policy.mean(torch.as_tensor(obs)).numpy()
    assert np.mean((pred - actions) ** 2) < 0.02 * np.var(actions)


def test_conjugate_gradient_solves_an_spd_system() -> None:
    rng = np.random.default_rng(1)
    m = rng.standard_normal((6, 6))
    a = torch.as_tensor(m @ m.T + 0.5 * np.eye(6))
    b = torch.as_tensor(rng.standard_normal(6))
    exact = torch.linalg.solve(a, b)
    x = conjugate_gradient(lambda v: a @ v, b, iters=10)
    assert torch.allclose(x, exact, atol=1e-8)
    # Fewer iterations: CG's error in the A-norm shrinks monotonically from x0 = 0.
    errors = []
    for iters in (1, 2, 4):
        e = exact - conjugate_gradient(lambda v: a @ v, b, iters=iters)
        errors.append(float(e @ a @ e))
    assert float(exact @ a @ exact) > errors[0] > errors[1] > errors[2] > 0


def test_fisher_vector_product_matches_the_explicit_fisher() -> None:
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(3, 2, hidden=(4,))
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([-0.3, 0.2]))
        policy.mean_net[-1].weight.normal_()  # a non-trivial mean (the default head starts tiny)
    obs = torch.randn(7, 3)
    npg = NPG(policy, ValueMLP(3), NPGArgs(cg_damping=0.0), horizon=10)
    params = [p for p in policy.parameters() if p.requires_grad]
    n_total = sum(p.numel() for p in params)
    n_log_std = policy.log_std.numel()
    # Explicit Fisher of a diagonal Gaussian: J_mu^T Sigma^-1 J_mu averaged over states; 2 I for the log std.
    mean_params = [p for p in params if p is not policy.log_std]
    inv_var = torch.exp(-2 * policy.log_std.detach())
    blocks = torch.zeros(n_total - n_log_std, n_total - n_log_std)
    for s in obs:
        jac = torch.autograd.functional.jacobian(
            lambda *ps, s=s: _mean_with(policy, mean_params, ps, s), tuple(mean_params))
        j = torch.cat([ji.reshape(2, -1) for ji in jac], 1)
        blocks += j.T @ torch.diag(inv_var) @ j / len(obs)
    # Place the blocks where flat_params puts each parameter (log_std's cross terms are zero).
    is_log_std = torch.cat([torch.full((p.numel(),), p is policy.log_std) for p in params])
    fisher = torch.zeros(n_total, n_total)
    mean_idx, std_idx = torch.nonzero(~is_log_std).ravel(), torch.nonzero(is_log_std).ravel()
    fisher[mean_idx[:, None], mean_idx[None, :]] = blocks
    fisher[std_idx[:, None], std_idx[None, :]] = 2 * torch.eye(n_log_std)
    fvp = torch.stack([npg.fisher_vector_product(obs, e) for e in torch.eye(n_total)], 1)
    assert torch.allclose(fvp, fisher, atol=1e-5)


def _mean_with(policy: GaussianMLPPolicy, params: list, values: tuple, s: torch.Tensor) -> torch.Tensor:
    """mu(s) with ``params`` replaced by ``values`` (for an explicit Jacobian)."""
    return torch.func.functional_call(policy.mean_net, {n: v for (n, _), v in
                                                        zip(policy.mean_net.named_parameters(), values)},
                                      (policy.normalizer(s),))


def test_gae_matches_a_hand_computation() -> None:
    rewards, values = np.array([1.0, 2.0, 3.0]), np.array([0.5, 1.0, 1.5])
    gamma, lam, last = 0.9, 0.8, 2.0
    d0, d1, d2 = 1 + 0.9 * 1.0 - 0.5, 2 + 0.9 * 1.5 - 1.0, 3 + 0.9 * 2.0 - 1.5
    expected = [d0 + 0.72 * d1 + 0.72**2 * d2, d1 + 0.72 * d2, d2]
    assert np.allclose(gae(rewards, values, gamma, lam, last), expected)
    # lambda = 1 with a zero value function: plain discounted returns.
    assert np.allclose(gae(rewards, np.zeros(3), 0.5, 1.0), [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3])


def _pendulum_paths(policy: GaussianMLPPolicy, n: int = 3) -> list:
    """``n`` rollouts of ``policy`` on the 20-step Pendulum."""
    return LocalSampler(PENDULUM, workers=1).sample(policy_arrays(policy), n, seed=0, iteration=0)


def test_dapg_demo_weight_decays_by_lambda1_and_mjrl_drops_max_advantage() -> None:
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(3, 1)
    paths, value = _pendulum_paths(policy), ValueMLP(3)
    weights = {}
    for rule in ("paper", "mjrl"):
        dapg = DAPG(policy, value, DAPGArgs(lambda0=0.1, lambda1=0.9, demo_weight=rule), horizon=20,
                    demo_obs=np.zeros((5, 3)), demo_actions=np.zeros((5, 1)))
        batches = [dapg.build_batch(paths, iteration=k) for k in (0, 3)]
        assert all(b.extra_weights.shape == (5,) and len(set(b.extra_weights.tolist())) == 1 for b in batches)
        w0, w3 = (float(b.extra_weights[0]) for b in batches)
        assert w3 / w0 == pytest.approx(0.9**3)
        weights[rule] = w0
    # Same value net, same paths: the two rules differ by exactly the batch's largest advantage.
    assert weights["paper"] / weights["mjrl"] == pytest.approx(float(batches[0].advantages.max()), rel=1e-5)


def test_dapg_with_lambda0_zero_is_exactly_npg() -> None:
    demos = {"demo_obs": np.random.default_rng(0).uniform(-1, 1, (9, 3)),
             "demo_actions": np.random.default_rng(1).uniform(-2, 2, (9, 1))}

    def updated(algo_cls, args, **extra) -> torch.Tensor:
        torch.manual_seed(3)
        policy, value = GaussianMLPPolicy(3, 1), ValueMLP(3)
        algo = algo_cls(policy, value, args, horizon=20, **extra)
        algo.update_policy(algo.build_batch(_pendulum_paths(policy), iteration=0))
        return flat_params(policy)

    npg = updated(NPG, NPGArgs())
    assert torch.equal(updated(DAPG, DAPGArgs(lambda0=0.0), **demos), npg)
    assert not torch.allclose(updated(DAPG, DAPGArgs(lambda0=0.1), **demos), npg)


def test_npg_step_reaches_the_kl_of_its_normalized_step() -> None:
    # alpha = sqrt(delta / g.F^-1 g) makes the quadratic model of the KL exactly delta / 2 (CG's iterate d
    # satisfies d.F d = g.d after any number of iterations); a small step stays in that model's range.
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(4, 2)
    stats = NPG(policy, ValueMLP(4), NPGArgs(step_size=0.01), horizon=10).update_policy(_random_batch(policy, 256, 1))
    assert stats["kl"] == pytest.approx(0.005, rel=0.1)
    assert stats["surrogate_gain"] > 0


def test_trpo_line_search_keeps_kl_within_max_kl() -> None:
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(4, 2)
    batch = _random_batch(policy, 256, seed=1)
    trpo = TRPO(policy, ValueMLP(4), TRPOArgs(max_kl=1e-3), horizon=10)
    before = flat_params(policy)
    stats = trpo.update_policy(batch)
    assert stats["accepted"] == 1.0 and stats["surrogate_gain"] > 0
    assert 0 < stats["kl"] <= 1e-3
    assert not torch.equal(before, flat_params(policy))


def test_numpy_mean_matches_torch() -> None:
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(5, 3)
    policy.normalizer.fit(np.random.default_rng(0).standard_normal((50, 5)) * 3 + 1)
    obs = np.random.default_rng(1).standard_normal((8, 5))
    with torch.no_grad():
        expected = policy.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    assert np.allclose(numpy_mean_action(policy_arrays(policy), obs), expected, atol=1e-5)


# ---- sampling, envs, demos ------------------------------------------------------
def test_sampler_is_identical_with_one_and_two_workers() -> None:
    torch.manual_seed(0)
    arrays = policy_arrays(GaussianMLPPolicy(3, 1))
    one = LocalSampler(PENDULUM, workers=1).sample(arrays, 5, seed=7, iteration=2)
    two_sampler = LocalSampler(PENDULUM, workers=2)
    try:
        two = two_sampler.sample(arrays, 5, seed=7, iteration=2)
    finally:
        two_sampler.close()
    assert [t.seed for t in one] == [t.seed for t in two]
    for a, b in zip(one, two):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.rewards, b.rewards)
    # Another iteration draws other episodes.
    other = LocalSampler(PENDULUM, workers=1).sample(arrays, 1, seed=7, iteration=3)
    assert not np.array_equal(other[0].obs, one[0].obs)


def test_envs_per_worker_groups_do_not_depend_on_the_worker_count() -> None:
    torch.manual_seed(0)
    arrays = policy_arrays(GaussianMLPPolicy(3, 1))
    one = LocalSampler(PENDULUM, workers=1, envs_per_worker=3).sample(arrays, 7, seed=7, iteration=2)
    again = LocalSampler(PENDULUM, workers=1, envs_per_worker=3).sample(arrays, 7, seed=7, iteration=2)
    two_sampler = LocalSampler(PENDULUM, workers=2, envs_per_worker=3)
    try:
        two = two_sampler.sample(arrays, 7, seed=7, iteration=2)
    finally:
        two_sampler.close()
    assert len(one) == 7 and [t.seed for t in one] == [t.seed for t in two] == [t.seed for t in again]
    for a, b, c in zip(one, two, again):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.rewards, b.rewards) and np.array_equal(a.obs, c.obs)
        assert a.length == 20 and a.obs.shape == (20, 3) and a.last_obs.shape == (3,)
    # The lockstep episodes are distinct episodes, not copies of one another.
    assert not np.array_equal(one[0].obs, one[1].obs)


def test_the_fast_path_keeps_wrappers_that_change_numbers() -> None:
    import gymnasium
    from gymnasium.wrappers import TransformReward

    from manyhands.learn.sampler import rollout_batch, trajectory_seed

    torch.manual_seed(0)
    arrays = policy_arrays(GaussianMLPPolicy(3, 1))
    plain = [gymnasium.make("Pendulum-v1", max_episode_steps=5) for _ in range(2)]
    doubled = [TransformReward(gymnasium.make("Pendulum-v1", max_episode_steps=5), lambda r: 2 * r)
               for _ in range(2)]
    seqs = [trajectory_seed(0, 0, 0, i) for i in range(2)]
    a = rollout_batch(plain, arrays, seqs, deterministic=False)
    b = rollout_batch(doubled, arrays, seqs, deterministic=False)
    assert [t.length for t in a] == [5, 5] == [t.length for t in b]
    assert all(np.array_equal(2 * x.rewards, y.rewards) and np.array_equal(x.obs, y.obs) for x, y in zip(a, b))


@pytest.mark.parametrize(("weight_decay", "features"), [(0.0, "normalized"), (1e-1, "mjrl")])
def test_the_numpy_value_fit_follows_autograd_and_torch_adam(weight_decay: float, features: str) -> None:
    from manyhands.learn.sampler import Trajectory
    from manyhands.learn.value_fit import ValueFit, discounted_returns

    rng = np.random.default_rng(0)
    paths = [Trajectory(rng.standard_normal((30, 3)).astype(np.float32), np.zeros((30, 1), np.float32),
                        rng.standard_normal(30), np.zeros(3, np.float32), False, False, i) for i in range(4)]
    torch.manual_seed(0)
    fast, ref = ValueMLP(3, features=features), ValueMLP(3, features=features)
    ref.load_state_dict(fast.state_dict())
    fit = ValueFit(fast, 30, 0.99, epochs=2, batch_size=16, lr=1e-2, seed=1, weight_decay=weight_decay)
    # The reference: autograd on the loss of ValueFit.fit, torch's Adam, the same minibatch order.
    opt = torch.optim.Adam(ref.parameters(), lr=1e-2, weight_decay=weight_decay)
    obs = torch.as_tensor(np.concatenate([p.obs for p in paths]))
    t = torch.as_tensor(np.concatenate([np.arange(30)] * 4), dtype=torch.float32)
    ret = torch.as_tensor(np.concatenate([discounted_returns(p.rewards, 0.99) for p in paths]), dtype=torch.float32)
    ref.return_scale.fill_(float(ret.abs().mean()))
    ref.scale_fitted.fill_(True)
    for iteration in range(2):
        mse = fit.fit(paths, iteration)
        generator = torch.Generator().manual_seed(1 * 100_003 + iteration)
        for _ in range(2):
            order = torch.randperm(len(obs), generator=generator)
            for start in range(0, len(obs), 16):
                idx = order[start:start + 16]
                loss = (((ref(obs[idx], t[idx], 30) - ret[idx]) / ref.return_scale) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
    with torch.no_grad():
        assert mse == pytest.approx(float(((ref(obs, t, 30) - ret) ** 2).mean()), rel=1e-4)
    for a, b in zip(fast.parameters(), ref.parameters()):
        assert torch.allclose(a, b, atol=1e-5)
    # Adam's state is the torch optimizer's, in its format: a checkpoint resumes it.
    state, ref_state = fit.optimizer.state_dict()["state"], opt.state_dict()["state"]
    assert float(state[0]["step"]) == float(ref_state[0]["step"]) == 2 * 2 * 8
    assert torch.allclose(state[0]["exp_avg_sq"], ref_state[0]["exp_avg_sq"], rtol=1e-3, atol=1e-10)


@pytest.mark.slow
def test_ray_backend_gives_the_local_rollouts() -> None:
    ray = pytest.importorskip("ray")
    from manyhands.learn.sampler import RaySampler

    torch.manual_seed(0)
    arrays = policy_arrays(GaussianMLPPolicy(3, 1))
    local = LocalSampler(PENDULUM, workers=1).sample(arrays, 3, seed=1, iteration=0)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        remote = RaySampler(PENDULUM, workers=1).sample(arrays, 3, seed=1, iteration=0)
    finally:
        ray.shutdown()
    assert all(np.array_equal(a.obs, b.obs) for a, b in zip(local, remote))


def test_adroit_reward_sign_is_restored() -> None:
    fixed = EnvSpec("AdroitHandDoor-v1").make()
    raw = EnvSpec("AdroitHandDoor-v1", fix_adroit_reward=False).make()
    fixed.reset(seed=0)
    raw.reset(seed=0)
    action = np.zeros(fixed.action_space.shape, dtype=np.float32)
    _, r_fixed, _, _, info = fixed.step(action)
    _, r_raw, _, _, _ = raw.step(action)
    env = fixed.unwrapped
    dist = np.linalg.norm(env.data.site_xpos[env.grasp_site_id] - env.data.site_xpos[env.handle_site_id])
    assert dist > 0.05
    assert r_fixed == pytest.approx(r_raw - 0.2 * dist)
    assert info["reward_sign_fix"] == pytest.approx(-0.2 * dist)
    # The sign is DAPG's: moving the palm away lowers the reward.


def test_demos_roundtrip_and_space_checks(tmp_path: Path) -> None:
    import gymnasium

    path = _pendulum_demos(tmp_path / "d.npz", episodes=4, length=7)
    demos = load_demos(path)
    assert len(demos) == 4 and demos.obs.shape == (28, 3) and demos.actions.shape == (28, 1)
    assert len(load_demos(path, num=2)) == 2
    env = gymnasium.make("Pendulum-v1")
    check_spaces(demos, env.observation_space, env.action_space)
    with pytest.raises(ValueError, match="size"):
        check_spaces(Demos([(np.zeros((3, 4), np.float32), np.zeros((3, 1), np.float32))]),
                     env.observation_space, env.action_space)
    with pytest.raises(ValueError, match="action space"):
        check_spaces(Demos([(np.zeros((3, 3), np.float32), np.full((3, 1), 5.0, np.float32))]),
                     env.observation_space, env.action_space)
    # HDF5 with one group per episode (Minari-like: one more observation than actions).
    import h5py

    with h5py.File(tmp_path / "d.h5", "w") as f:
        for i in range(2):
            f[f"episode_{i}/observations"] = np.ones((6, 3))
            f[f"episode_{i}/actions"] = np.zeros((5, 1))
    h5 = load_demos(tmp_path / "d.h5")
    assert len(h5) == 2 and h5.obs.shape == (10, 3)


# ---- the CLI end to end -----------------------------------------------------
def _train_args(out: Path, demos: Path, iterations: int, *extra: str) -> list[str]:
    return ["train", "--algo", "dapg", "--env", "Pendulum-v1", "--max-episode-steps", "20", "--demos", str(demos),
            "--seed", "0", "--iterations", str(iterations), "--trajectories-per-iter", "4", "--workers", "1",
            "--checkpoint-every", "1", "--quiet", "--out", str(out), *extra]


def test_train_resume_eval_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    demos = _pendulum_demos(tmp_path / "demos.npz")
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert main(_train_args(straight, demos, 3)) == 0
    assert main(_train_args(resumed, demos, 2)) == 0
    rows = (resumed / "progress.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 and rows[0].startswith("iteration,env_steps,mean_return")
    assert {"policy.pt", "value.pt", "value_optim.pt", "state.json"} <= {
        p.name for p in (resumed / "checkpoint").iterdir()}
    assert json.loads((resumed / "checkpoint" / "state.json").read_text())["next_iteration"] == 2
    # A second plain train into the same folder is refused; --resume continues to 3 iterations.
    assert main(_train_args(resumed, demos, 3)) == 2
    assert main(["train", "--resume", "--iterations", "3", "--quiet", "--out", str(resumed)]) == 0
    assert len((resumed / "progress.csv").read_text().strip().splitlines()) == 1 + 3
    # The resumed run computed exactly what the uninterrupted one did.
    a = torch.load(straight / "checkpoint" / "policy.pt", weights_only=True)
    b = torch.load(resumed / "checkpoint" / "policy.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    capsys.readouterr()

    assert main(["eval", str(resumed), "--episodes", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 3 and result["deterministic"] is True
    # Evaluation episodes come from their own seed stream: evaluating again gives the same numbers.
    assert main(["eval", str(resumed), "--episodes", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == result

    trpo = tmp_path / "trpo"
    assert main(["train", "--algo", "trpo", "--env", "Pendulum-v1", "--max-episode-steps", "20",
                 "--iterations", "2", "--trajectories-per-iter", "4", "--workers", "1", "--quiet",
                 "--out", str(trpo)]) == 0
    assert main(["report", str(straight), str(resumed), str(trpo), "--out", str(tmp_path / "report")]) == 0
    png = (tmp_path / "report" / "curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    md = (tmp_path / "report" / "table.md").read_text()
    assert md.startswith("| Task | - RL | - DAPG |") and "| Pendulum |" in md
    table = json.loads((tmp_path / "report" / "table.json").read_text())
    assert table["Pendulum"]["-"]["DAPG"]["n"] == 2 and table["Pendulum"]["-"]["RL"]["n"] == 1


def test_train_rejects_dapg_without_demos(tmp_path: Path) -> None:
    assert main(["train", "--algo", "dapg", "--env", "Pendulum-v1", "--out", str(tmp_path / "x"), "--quiet"]) == 2


def test_minari_datasets_load_through_minari(monkeypatch: pytest.MonkeyPatch) -> None:
    import types

    import minari

    episodes = [types.SimpleNamespace(observations=np.ones((4, 3)), actions=np.zeros((3, 1))) for _ in range(2)]
    calls = []

    def fake_load(dataset_id: str, download: bool = False) -> types.SimpleNamespace:
        calls.append((dataset_id, download))
        return types.SimpleNamespace(iterate_episodes=lambda: iter(episodes))

    monkeypatch.setattr(minari, "load_dataset", fake_load)
    demos = load_demos("manyhands/relocate-tomato-v0")
    assert calls == [("manyhands/relocate-tomato-v0", False)]  # local only, never a download
    assert len(demos) == 2 and demos.obs.shape == (6, 3)  # the final observation is dropped


def test_ablate_runs_each_condition_and_reports_by_label(tmp_path: Path) -> None:
    demos = _pendulum_demos(tmp_path / "demos.npz", episodes=4)
    out = tmp_path / "ablate"
    assert main(["ablate", "--factor", "num_demos", "--values", "2", "4", "--seeds", "0", "--env", "Pendulum-v1",
                 "--object", "", "--hand", "", "--demos", str(demos), "--max-episode-steps", "10",
                 "--iterations", "1", "--trajectories-per-iter", "2", "--workers", "1", "--quiet",
                 "--out", str(out)]) == 0
    configs = [json.loads((out / f"num_demos_{n}" / "seed0" / "config.json").read_text()) for n in (2, 4)]
    assert [c["num_demos"] for c in configs] == [2, 4] and configs[0]["label"] == "num_demos=2"
    assert (out / "report" / "curves.png").stat().st_size > 1000


def test_a_killed_run_resumes_from_its_last_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from manyhands.learn import sampler as sampler_module
    from manyhands.learn.runner import load_config, train

    demos = _pendulum_demos(tmp_path / "demos.npz")
    args = ["--checkpoint-every", "2"]
    assert main(_train_args(tmp_path / "straight", demos, 4, *args)) == 0

    real_sample = sampler_module.LocalSampler.sample

    def dying_sample(self, arrays, n, seed, iteration, *rest, **kw):
        if iteration == 3:
            raise KeyboardInterrupt  # the run is killed while sampling iteration 3
        return real_sample(self, arrays, n, seed, iteration, *rest, **kw)

    monkeypatch.setattr(sampler_module.LocalSampler, "sample", dying_sample)
    killed = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):
        main(_train_args(killed, demos, 4, *args))
    # Iterations 0-1 were logged (iteration 2's row comes with its value fit, which runs while iteration
    # 3 samples), the checkpoint holds 0-1: iteration 2 is lost and redone.
    assert len((killed / "progress.csv").read_text().strip().splitlines()) == 1 + 2
    assert json.loads((killed / "checkpoint" / "state.json").read_text())["next_iteration"] == 2
    monkeypatch.setattr(sampler_module.LocalSampler, "sample", real_sample)
    train(load_config(killed), resume=True, progress=False)
    rows = (killed / "progress.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]
    a = torch.load(tmp_path / "straight" / "checkpoint" / "policy.pt", weights_only=True)
    b = torch.load(killed / "checkpoint" / "policy.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)


# ---- learning progress ------------------------------------------------------
def _pendulum_controller_demos(path: Path, episodes: int = 10, length: int = 50) -> Path:
    """Pendulum demos of a hand-made controller: pump energy, then PD near the top (good, not optimal)."""
    import gymnasium

    env = gymnasium.make("Pendulum-v1", max_episode_steps=length)
    eps = []
    for k in range(episodes):
        o, _ = env.reset(seed=1000 + k)
        obs, act = [], []
        for _ in range(length):
            a = np.clip([-(10 * o[1] + 2 * o[2]) if o[0] > 0.8 else 2.0 * np.sign(o[2])], -2, 2)
            obs.append(o)
            act.append(a.astype(np.float32))
            o, *_ = env.step(act[-1])
        eps.append((np.array(obs, np.float32), np.array(act)))
    save_npz(path, Demos(eps))
    return path


def _trained_return(tmp_path: Path, name: str, algo: str, iterations: int, demos: Path | None = None) -> float:
    """Mean return of the deterministic policy after ``iterations`` updates on the 50-step Pendulum."""
    from manyhands.learn.config import ARGS_CLASS, TrainConfig
    from manyhands.learn.evaluate import evaluate
    from manyhands.learn.runner import train

    config = TrainConfig(algo=algo, env=EnvSpec("Pendulum-v1", max_episode_steps=50), out=tmp_path / name,
                         demos=None if demos is None else str(demos), iterations=iterations,
                         trajectories_per_iter=40, workers=1, algo_args=ARGS_CLASS[algo]())
    train(config, progress=False)
    return evaluate(tmp_path / name, episodes=20)["mean_return"]


def test_npg_improves_the_return_on_pendulum(tmp_path: Path) -> None:
    before = _trained_return(tmp_path, "before", "npg", 0)
    after = _trained_return(tmp_path, "after", "npg", 20)
    assert after > before + 60  # measured: -299 -> -180


def test_dapg_with_demos_beats_behaviour_cloning_alone(tmp_path: Path) -> None:
    demos = _pendulum_controller_demos(tmp_path / "demos.npz")
    bc = _trained_return(tmp_path, "bc", "bc", 1, demos)
    dapg = _trained_return(tmp_path, "dapg", "dapg", 20, demos)
    assert dapg > bc + 80  # measured: BC -338, DAPG -161


def test_bc_can_set_the_log_std_from_the_demo_actions() -> None:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((500, 3)).astype(np.float32)
    actions = (rng.standard_normal((500, 2)) * [0.2, 1.5]).astype(np.float32)
    torch.manual_seed(0)
    kept, spread = GaussianMLPPolicy(3, 2, init_log_std=-0.5), GaussianMLPPolicy(3, 2)
    behaviour_clone(kept, obs, actions, BCArgs(epochs=1))
    behaviour_clone(spread, obs, actions, BCArgs(epochs=1, log_std="demos"))
    assert torch.equal(kept.log_std.detach(), torch.full((2,), -0.5))
    assert np.allclose(spread.log_std.detach().exp().numpy(), actions.std(0), rtol=1e-4)


# ---- every hyper-parameter is a flag --------------------------------------------
def test_algorithm_settings_are_flags_and_reach_the_config(tmp_path: Path) -> None:
    demos = _pendulum_demos(tmp_path / "demos.npz")
    flags = ["--gamma", "0.9", "--gae-lambda", "0.8", "--cg-iters", "3", "--cg-damping", "0.01",
             "--vf-epochs", "1", "--vf-batch-size", "16", "--vf-lr", "0.01", "--bc-epochs", "2", "--bc-lr", "0.01",
             "--lambda0", "0.2", "--demo-weight", "mjrl", "--bc-log-std", "demos", "--hidden", "8", "8",
             "--init-log-std", "-1", "--envs-per-worker", "3", "--vf-weight-decay", "0.01", "--vf-features", "mjrl",
             "--surrogate", "mjrl", "--bc-transforms", "--value-hidden", "16"]
    assert main(_train_args(tmp_path / "run", demos, 1, *flags)) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["envs_per_worker"] == 3 and config["format"] == 4
    assert config["algo_args"] == {
        "gamma": 0.9, "gae_lambda": 0.8, "step_size": 0.05, "cg_iters": 3, "cg_damping": 0.01,
        "fisher_subsample": 1, "vf_epochs": 1, "vf_batch_size": 16, "vf_lr": 0.01, "lambda0": 0.2,
        "lambda1": 0.95, "demo_weight": "mjrl", "vf_weight_decay": 0.01, "vf_features": "mjrl", "surrogate": "mjrl"}
    assert config["bc"] == {"epochs": 2, "batch_size": 32, "lr": 0.01, "log_std": "demos", "transforms": True}
    assert config["hidden"] == [8, 8] and config["init_log_std"] == -1 and config["value_hidden"] == [16]
    assert torch.load(tmp_path / "run" / "checkpoint" / "value.pt", weights_only=True)["net.0.weight"].shape \
        == (16, 3 + 4)
    assert torch.load(tmp_path / "run" / "checkpoint" / "policy.pt", weights_only=True)["mean_net.0.weight"].shape \
        == (8, 3)
    # A setting of another algorithm is refused, not ignored; so is a resume that changes one.
    assert main(_train_args(tmp_path / "other", demos, 1, "--max-kl", "0.1")) == 2
    assert main(["train", "--resume", "--gamma", "0.5", "--quiet", "--out", str(tmp_path / "run")]) == 2
    assert main(["train", "--resume", "--gamma", "0.9", "--hidden", "8", "8", "--iterations", "2", "--quiet",
                 "--out", str(tmp_path / "run")]) == 0


# ---- --preset mjrl ----------------------------------------------------------
def _parsed_config(tmp_path: Path, *flags: str):
    """The TrainConfig that ``manyhands train`` would run for ``flags`` (Pendulum, dapg)."""
    from manyhands.cli.learn import _config_from_args
    from manyhands.cli.main import build_parser

    args = build_parser().parse_args(["train", "--env", "Pendulum-v1", "--demos", str(tmp_path / "d.npz"),
                                      "--out", str(tmp_path / "run"), *flags])
    return _config_from_args(args, args.seed)


# What mjrl's DAPG runs (hand_dapg dapg/examples/dapg.txt; mjrl's dapg.py, gaussian_mlp.py, mlp_baseline.py).
MJRL = {"hidden": (32, 32), "init_log_std": 0.0, "value_hidden": (128, 128), "trajectories_per_iter": 200,
        "iterations": 100}
MJRL_BC = {"epochs": 5, "batch_size": 32, "lr": 1e-3, "log_std": "demos", "transforms": True}
MJRL_DAPG = {"gamma": 0.995, "gae_lambda": 0.97, "step_size": 0.05, "cg_iters": 10, "cg_damping": 1e-4,
             "fisher_subsample": 1, "vf_epochs": 2, "vf_batch_size": 64, "vf_lr": 1e-3, "vf_weight_decay": 1e-3,
             "vf_features": "mjrl", "lambda0": 1e-2, "lambda1": 0.95, "demo_weight": "mjrl", "surrogate": "mjrl"}


def test_preset_mjrl_sets_mjrl_settings_and_given_flags_override_it(tmp_path: Path) -> None:
    from dataclasses import fields

    config = _parsed_config(tmp_path, "--preset", "mjrl")
    assert {k: getattr(config, k) for k in MJRL} == MJRL
    assert {k: getattr(config.bc, k) for k in MJRL_BC} == MJRL_BC
    assert {k: getattr(config.algo_args, k) for k in MJRL_DAPG} == MJRL_DAPG
    # Every DAPG setting is the preset's: none left at a project default by accident.
    assert {f.name for f in fields(DAPGArgs)} == set(MJRL_DAPG)
    mixed = _parsed_config(tmp_path, "--preset", "mjrl", "--lambda0", "0.05", "--value-hidden", "64",
                           "--no-bc-transforms")
    assert (mixed.algo_args.lambda0, mixed.value_hidden, mixed.bc.transforms) == (0.05, (64,), False)
    assert mixed.algo_args.lambda1 == 0.95 and mixed.init_log_std == 0.0
    # On another algorithm the preset sets the settings that algorithm has.
    npg = _parsed_config(tmp_path, "--preset", "mjrl", "--algo", "npg")
    assert npg.algo_args == NPGArgs(vf_weight_decay=1e-3, vf_features="mjrl") and npg.value_hidden == (128, 128)


def test_a_default_config_is_the_dataclass_defaults(tmp_path: Path) -> None:
    from manyhands.learn.config import TrainConfig

    config = _parsed_config(tmp_path)
    assert config == TrainConfig(algo="dapg", env=EnvSpec("Pendulum-v1"), out=tmp_path / "run",
                                 demos=str(tmp_path / "d.npz"), algo_args=DAPGArgs())
    assert config.bc == BCArgs() and config.algo_args == DAPGArgs()
    assert (config.value_hidden, config.bc.transforms, config.algo_args.vf_weight_decay,
            config.algo_args.vf_features, config.algo_args.surrogate) == (None, False, 0.0, "normalized", "paper")


def test_preset_runs_record_resolved_fields_and_resume_treats_the_preset_as_flags(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    demos = _pendulum_demos(tmp_path / "demos.npz")
    preset, plain = tmp_path / "preset", tmp_path / "plain"
    assert main(_train_args(preset, demos, 1, "--preset", "mjrl", "--lambda0", "0.05")) == 0
    saved = json.loads((preset / "config.json").read_text())
    assert "preset" not in saved and saved["value_hidden"] == [128, 128] and saved["bc"]["transforms"] is True
    assert saved["algo_args"]["lambda0"] == 0.05 and saved["algo_args"]["surrogate"] == "mjrl"
    # The run folder alone says what ran: resuming needs no --preset, and the same preset agrees with it.
    assert main(_train_args(preset, demos, 2, "--resume")) == 0
    assert main(_train_args(preset, demos, 3, "--resume", "--preset", "mjrl", "--lambda0", "0.05")) == 0
    capsys.readouterr()
    # The preset's lambda0 (1e-2) differs from the run's 0.05: refused like a differing flag.
    assert main(_train_args(preset, demos, 4, "--resume", "--preset", "mjrl")) == 2
    assert "--lambda0 0.01 (the run has 0.05)" in capsys.readouterr().err
    assert main(_train_args(plain, demos, 1)) == 0
    assert main(_train_args(plain, demos, 2, "--resume", "--preset", "mjrl")) == 2
    assert "--value-hidden" in capsys.readouterr().err


def test_mjrl_surrogate_scales_advantages_and_demo_weights_like_mjrl() -> None:
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(3, 1)
    paths = _pendulum_paths(policy)
    rng = np.random.default_rng(1)
    demo_obs, demo_act = rng.standard_normal((7, 3)).astype(np.float32), rng.standard_normal((7, 1)).astype(np.float32)
    args = {"lambda0": 0.3, "lambda1": 0.9, "demo_weight": "mjrl"}
    value = ValueMLP(3)  # one baseline for both: the same GAE advantages
    paper = DAPG(policy, value, DAPGArgs(**args), 20, demo_obs, demo_act).build_batch(paths, 2)
    mjrl_algo = DAPG(policy, value, DAPGArgs(**args, surrogate="mjrl"), 20, demo_obs, demo_act)
    mjrl = mjrl_algo.build_batch(paths, 2)
    n, m = 60, 7
    adv = paper.advantages.double()
    # mjrl: all_adv = 1e-2 * concat(adv / std(adv), lam0 lam1^k), averaged over all n + m samples.
    all_adv = 1e-2 * torch.cat([adv / adv.std(unbiased=False), torch.full((m,), 0.3 * 0.9**2, dtype=torch.float64)])
    assert torch.allclose(mjrl.advantages.double(), all_adv[:n] * n / (n + m), rtol=1e-5)
    assert torch.allclose(mjrl.extra_weights.double(), all_adv[n:] * n / (n + m), rtol=1e-6)
    # The surrogate's gradient is mjrl's: mean over on-policy and demo samples of ratio * all_adv.
    obs, act = torch.cat([mjrl.obs, mjrl.extra_obs]), torch.cat([mjrl.actions, mjrl.extra_actions])
    old = policy.log_prob(obs, act).detach()
    params = list(policy.parameters())
    ref = torch.autograd.grad(((policy.log_prob(obs, act) - old).exp() * all_adv.float()).mean(), params)
    ours = torch.autograd.grad(mjrl_algo.surrogate(mjrl, old[:n], old[n:]), params)
    for a, b in zip(ours, ref):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-9)


def test_bc_transforms_reproduce_demo_actions_on_shifted_scaled_observations() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (512, 3))
    obs = (100.0 + 50.0 * x).astype(np.float32)  # far from zero mean / unit std
    actions = (20.0 + 8.0 * np.tanh(x @ [[1.0, -0.5], [0.3, 0.8], [-0.6, 0.2]])).astype(np.float32)
    errors = {}
    for transforms in (True, False):
        torch.manual_seed(0)
        policy = GaussianMLPPolicy(3, 2, action_transform=transforms)
        policy.normalizer.fit(obs)
        behaviour_clone(policy, obs, actions, BCArgs(epochs=20, transforms=transforms))
        with torch.no_grad():
            mean = policy.mean(torch.as_tensor(obs)).numpy()
        errors[transforms] = float(np.abs(mean - actions).mean())
        # The torch-free rollout workers compute the same mean, transform included.
        assert np.allclose(numpy_mean_action(policy_arrays(policy), obs.astype(np.float64)), mean, atol=1e-3)
    assert errors[True] < 0.1 * actions.std() and errors[True] < 0.1 * errors[False]
    assert not hasattr(GaussianMLPPolicy(3, 2), "act_scale")  # the default policy's checkpoints are unchanged


def test_mjrl_value_features_are_clipped_obs_and_four_time_powers() -> None:
    from manyhands.learn.policies import value_features

    obs = torch.tensor([[0.0, 50.0, -3.0], [200.0, -0.5, 1.0]])
    steps = torch.tensor([0.0, 500.0])
    feats = value_features("mjrl", obs, obs, steps, horizon=100)
    assert feats.shape == (2, 3 + 4)
    assert torch.allclose(feats[:, :3], torch.tensor([[0.0, 1.0, -0.3], [1.0, -0.05, 0.1]]))
    assert torch.allclose(feats[1, 3:], torch.tensor([0.5, 0.25, 0.125, 0.0625]))
    assert value_features("normalized", obs, obs, steps, horizon=1000).shape == (2, 4)
    value = ValueMLP(3, hidden=(128, 128), features="mjrl")
    assert value.net[0].in_features == 7 and value(obs, steps, 100).shape == (2,)
