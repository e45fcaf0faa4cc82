"""policies.rl.common.FusedAdam is torch's fused Adam without its per-step bookkeeping: same numbers."""

from __future__ import annotations

import torch

from policies.rl.common import EnsembleMLP, FusedAdam

torch.set_num_threads(1)


def _net() -> EnsembleMLP:
    torch.manual_seed(0)
    return EnsembleMLP(7, 1, (16, 16), n=2)


def _train(net: EnsembleMLP, opt: torch.optim.Optimizer, steps: int, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x, y = torch.randn(32, 7, generator=g), torch.randn(32, 1, generator=g)
        opt.zero_grad(set_to_none=True)
        (net(x) - y).pow(2).mean().backward()
        opt.step()


def test_fused_adam_matches_torch_fused_adam_bit_for_bit_and_resumes():
    ref_net, net = _net(), _net()
    ref = torch.optim.Adam(ref_net.parameters(), lr=1e-3, fused=True)
    opt = FusedAdam(net.parameters(), lr=1e-3)
    _train(ref_net, ref, 25)
    _train(net, opt, 25)
    assert opt._fast is not None  # the fast path ran
    for a, b in zip(ref_net.parameters(), net.parameters()):
        assert torch.equal(a, b)
    sa, sb = ref.state_dict(), opt.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    for k in sa["state"]:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa["state"][k][name], sb["state"][k][name]), (k, name)
    # a fresh optimizer loaded from the state (new state tensors) continues exactly as torch's does
    resumed_net = _net()
    resumed_net.load_state_dict(net.state_dict())
    resumed = FusedAdam(resumed_net.parameters(), lr=1e-3)
    resumed.load_state_dict(sb)
    _train(ref_net, ref, 5, seed=2)
    _train(resumed_net, resumed, 5, seed=2)
    for a, b in zip(ref_net.parameters(), resumed_net.parameters()):
        assert torch.equal(a, b)


def test_fused_adam_falls_back_when_a_parameter_has_no_gradient():
    net = _net()
    opt = FusedAdam(net.parameters(), lr=1e-3)
    _train(net, opt, 2)
    before = [p.detach().clone() for p in net.parameters()]
    opt.zero_grad(set_to_none=True)
    net.weights[0].grad = torch.ones_like(net.weights[0])  # only one parameter has a gradient
    opt.step()
    after = list(net.parameters())
    assert after[0] is net.weights[0] and not torch.equal(before[0], after[0])  # the one with a gradient moved
    assert all(torch.equal(b, a) for b, a in zip(before[1:], after[1:]))  # Adam.step skips the others
