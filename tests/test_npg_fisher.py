"""The Fisher-vector product in closed form equals the Hessian of the KL by double back-propagation."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="policy learning needs torch: pip install 'manyhands[learn]'")

from manyhands.learn import npg
from manyhands.learn.dapg import DAPG, DAPGArgs
from manyhands.learn.npg import NPG, NPGArgs, PolicyBatch, mlp_fisher_operator
from manyhands.learn.policies import GaussianMLPPolicy, ValueMLP, flat_params


def _policy(dtype: torch.dtype, transform: bool = False, hidden: tuple[int, ...] = (32, 32)) -> GaussianMLPPolicy:
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(9, 4, hidden=hidden, action_transform=transform)
    obs = torch.randn(500, 9) * 2.0 + 0.5
    policy.normalizer.fit(obs.numpy())
    with torch.no_grad():
        for p in policy.mean_net.parameters():
            p.normal_(0.0, 0.4)  # away from the small initial head: a mean with real curvature
        policy.log_std.uniform_(-1.5, 0.0)
        if transform:
            policy.act_scale.uniform_(0.3, 2.0)
            policy.act_shift.normal_()
    return policy.to(dtype)


@pytest.mark.parametrize("transform", [False, True])
@pytest.mark.parametrize("hidden", [(32, 32), (16,)])
def test_closed_form_fisher_is_the_kl_hessian_in_float64(transform: bool, hidden: tuple[int, ...]) -> None:
    policy = _policy(torch.float64, transform, hidden)
    obs = torch.randn(700, 9, dtype=torch.float64) * 2.0
    algo = NPG(policy, ValueMLP(9), NPGArgs(cg_damping=1e-3), horizon=10)
    closed = mlp_fisher_operator(policy, obs, 1e-3)
    assert closed is not None
    reference = algo.kl_hessian_operator(obs)
    for seed in range(3):
        v = torch.randn(flat_params(policy).numel(), dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        expected = reference(v)
        assert torch.allclose(closed(v), expected, rtol=1e-12, atol=1e-12 * float(expected.abs().max()))


def test_closed_form_fisher_in_float32_and_with_subsampling() -> None:
    policy = _policy(torch.float32)
    obs = torch.randn(3000, 9)
    for k in (1, 3):
        algo = NPG(policy, ValueMLP(9), NPGArgs(fisher_subsample=k), horizon=10)
        v = torch.randn(flat_params(policy).numel())
        got, expected = algo.fisher_operator(obs)(v), algo.kl_hessian_operator(obs)(v)
        assert torch.allclose(got, expected, rtol=1e-4, atol=1e-5 * float(expected.abs().max()))


def test_other_policies_take_the_kl_hessian() -> None:
    policy = _policy(torch.float64)
    policy.mean_net.append(torch.nn.Softsign())  # not a Linear / Tanh chain
    assert mlp_fisher_operator(policy, torch.randn(5, 9, dtype=torch.float64), 0.0) is None
    frozen = _policy(torch.float64)
    frozen.mean_net[0].weight.requires_grad_(False)  # a frozen layer has no tangent: still closed form
    algo = NPG(frozen, ValueMLP(9), NPGArgs(cg_damping=0.0), horizon=10)
    obs = torch.randn(50, 9, dtype=torch.float64)
    closed = mlp_fisher_operator(frozen, obs, 0.0)
    v = torch.randn(sum(p.numel() for p in frozen.parameters() if p.requires_grad), dtype=torch.float64)
    assert torch.allclose(closed(v), algo.kl_hessian_operator(obs)(v), rtol=1e-12, atol=1e-14)


def _dapg_update(monkeypatch, closed: bool) -> torch.Tensor:
    policy = _policy(torch.float64)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(400, 9, generator=g, dtype=torch.float64)
    demo_obs, demo_act = torch.randn(100, 9, generator=g), torch.randn(100, 4, generator=g)
    algo = DAPG(policy, ValueMLP(9), DAPGArgs(), 10, demo_obs.numpy(), demo_act.numpy())
    batch = PolicyBatch(obs, torch.randn(400, 4, generator=g, dtype=torch.float64),
                        torch.randn(400, generator=g, dtype=torch.float64), algo.demo_obs.double(),
                        algo.demo_actions.double(), torch.full((100,), 0.05, dtype=torch.float64))
    if not closed:
        monkeypatch.setattr(npg, "mlp_fisher_operator", lambda *args: None)
    algo.update_policy(batch)
    return flat_params(policy)


def test_an_update_with_the_closed_form_takes_the_kl_hessians_step(monkeypatch) -> None:
    with_closed = _dapg_update(monkeypatch, closed=True)
    with_hessian = _dapg_update(monkeypatch, closed=False)
    start = flat_params(_policy(torch.float64))
    assert not torch.allclose(with_closed, start)  # the update moved the policy
    assert torch.allclose(with_closed, with_hessian, rtol=1e-9, atol=1e-11)
