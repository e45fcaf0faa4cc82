"""BCM's critic target (eq. 2.3) differs from BCQ's (eq. 2.2) exactly by alpha_m * clip(tau_m ln pi, l_0, 0)."""

from __future__ import annotations

import numpy as np
import torch

from policies.features import INPUT_DIM as STATE_DIM  # the networks see the policy input
from policies.rl.bcm import BCM, BCMConfig
from policies.rl.bcq import BCQ, BCQConfig
from policies.rl.common import set_seed

torch.set_num_threads(1)


def _batch(b: int, g: torch.Generator) -> dict:
    return {"obs": torch.randn(b, STATE_DIM, generator=g), "act": torch.rand(b, 3, generator=g) * 2 - 1,
            "rew": torch.randn(b, 1, generator=g), "next_obs": torch.randn(b, STATE_DIM, generator=g),
            "not_done": (torch.rand(b, 1, generator=g) > 0.3).float()}


def test_bcm_target_minus_bcq_target_is_clipped_munchausen_term():
    torch.set_default_dtype(torch.float64)  # exactness check without float32 rounding noise
    try:
        g = set_seed(0)
        small = dict(hidden=(32, 32), vae_hidden=(32, 32))
        bcm = BCM(STATE_DIM, 3, BCMConfig(**small), g)
        bcq = BCQ(STATE_DIM, 3, BCQConfig(**small), torch.Generator().manual_seed(1))
        for name, m in bcm.modules().items():  # same nets
            bcq.modules()[name].load_state_dict(m.state_dict())
        with torch.no_grad():  # Q spread ~1 so that some terms clip at l_0 and some do not
            bcm.critic_target.weights[-1].mul_(30.0)
        bcq.critic_target.load_state_dict(bcm.critic_target.state_dict())
        batch = _batch(64, g)
        noise = bcm.draw_noise(64)  # same sampled noise for both
        y_bcq = bcq.compute_target(batch, noise)
        y_bcm = bcm.compute_target(batch, noise)

        # independent recomputation of alpha_m * clip(tau_m * ln pi(a_t|s_t), l_0, 0)
        cfg = bcm.cfg
        n = cfg.n_samples
        with torch.no_grad():
            s_rep = batch["obs"].repeat_interleave(n, 0)
            cand = bcm.actor_target(s_rep, bcm.vae.decode(s_rep, noise["z_mun"]))

            def q(s, a):
                qq = bcm.critic_target(torch.cat([s, a], -1))
                return cfg.lmbda * qq.min(0).values + (1 - cfg.lmbda) * qq.max(0).values

            qc = q(s_rep, cand).view(64, n)
            qb = q(batch["obs"], batch["act"])
            pi = torch.softmax(torch.cat([qc, qb], 1) / cfg.tau_m, 1)[:, -1:]
            term = cfg.alpha_m * (cfg.tau_m * torch.log(pi)).clamp(cfg.l0, 0.0)
        assert cfg.alpha_m == 0.9 and cfg.tau_m == 0.03 and cfg.l0 == -1.0
        torch.testing.assert_close(y_bcm - y_bcq, term, rtol=0, atol=1e-12)
        assert (term <= 0).all() and (term >= cfg.alpha_m * cfg.l0).all()
        clipped = (term == cfg.alpha_m * cfg.l0).double().mean()
        assert 0 < clipped < 1, "fixture should exercise both the clipped and the unclipped branch"
        # BCQ's own target really is eq. 2.2
        y_ref = batch["rew"] + batch["not_done"] * cfg.gamma * bcq.next_value(batch["next_obs"], noise["z_next"])
        torch.testing.assert_close(y_bcq, y_ref, rtol=0, atol=0)
    finally:
        torch.set_default_dtype(torch.float32)


def test_bcm_update_runs_and_is_finite():
    g = set_seed(3)
    bcm = BCM(STATE_DIM, 3, BCMConfig(hidden=(16, 16), vae_hidden=(16, 16)), g)
    m = bcm.update(_batch(32, g))
    assert all(np.isfinite(float(v)) for v in m.values())
