"""The paper's MLP: gradients match autograd and the old torch loop, padding is inert, Psi learns a linear map."""

import copy

import numpy as np
import pytest
import torch

from confsm.config import NetworkConfig
from confsm.core.mlp import MLPBank, SensorimotorModels


def autograd_step(w1, w2, x, t, eta, tau, n_in, n_out):
    """One plain gradient-descent step on 0.5 * mean |y - t|^2 of one network, via autograd (eq. 13-14)."""
    w1 = w1.clone().requires_grad_(True)
    w2 = w2.clone().requires_grad_(True)
    h = torch.tanh((x @ w1[:n_in] + w1[-1]) / tau)
    y = (h @ w2[:-1] + w2[-1])[:, :n_out]
    loss = 0.5 * ((y - t) ** 2).sum(1).mean()
    loss.backward()
    with torch.no_grad():
        return w1 - eta * w1.grad, w2 - eta * w2.grad


@torch.no_grad()
def torch_fit(w1, w2, tau, xs, ts, iterations, batch_size, eta, rng, chunk=1000):
    """The torch training loop `MLPBank.fit` ran before the numba kernel, on stacked, padded `w1`, `w2` in place."""
    n, count, hd = len(xs), xs[0].shape[0], w1.shape[2]
    x_all = torch.zeros(n, count, w1.shape[1], dtype=w1.dtype)  # inputs with a ones column last
    t_all = torch.zeros(n, count, w2.shape[2], dtype=w1.dtype)
    for k in range(n):
        x_all[k, :, : xs[k].shape[1]] = xs[k]
        t_all[k, :, : ts[k].shape[1]] = ts[k]
    x_all[:, :, -1] = 1.0
    b = batch_size
    h_aug = torch.ones(n, b, hd + 1, dtype=w1.dtype)
    h, h_t = h_aug[:, :, :hd], h_aug.transpose(1, 2)
    w2_t = w2[:, :hd, :].transpose(1, 2)
    pre, dh = torch.empty(n, b, hd, dtype=w1.dtype), torch.empty(n, b, hd, dtype=w1.dtype)
    y = torch.empty(n, b, w2.shape[2], dtype=w1.dtype)
    lr2 = -eta / b
    lr1 = lr2 / tau
    tanh_backward = torch.ops.aten.tanh_backward
    done = 0
    while done < iterations:
        m = min(chunk, iterations - done)
        idx = torch.from_numpy(rng.integers(0, count, m * b))
        xb = x_all[:, idx].view(n, m, b, -1).permute(1, 0, 2, 3).contiguous()
        xb_t = xb.transpose(2, 3).contiguous()
        tb = t_all[:, idx].view(n, m, b, -1).permute(1, 0, 2, 3).contiguous()
        for i in range(m):
            torch.bmm(xb[i], w1, out=pre)
            if tau != 1.0:
                pre.mul_(1.0 / tau)
            torch.tanh(pre, out=h)
            torch.bmm(h_aug, w2, out=y)
            y.sub_(tb[i])
            torch.bmm(y, w2_t, out=dh)
            dv = tanh_backward(dh, h)
            w2.baddbmm_(h_t, y, alpha=lr2)
            w1.baddbmm_(xb_t[i], dv, alpha=lr1)
        done += m


@pytest.mark.parametrize(
    ("dtype", "tau", "iterations"),
    # float32 (in use): rounding differs, and torch's float32 loop drifts from the float64 result by up to 1e-7 per
    # step here (the kernel: 2e-8), so a short run; in float64 only the algebra is left: 1e-14 apart over 3 chunks.
    [(torch.float32, 1.0, 10), (torch.float32, 0.7, 10), (torch.float64, 1.0, 2500), (torch.float64, 0.7, 2500)],
)
def test_kernel_matches_the_torch_loop(dtype, tau, iterations):
    g = torch.Generator().manual_seed(0)
    n_in, n_out = [4, 3], [2, 1]  # Psi narrower: padding on both layers
    xs = [(torch.rand(40, k, generator=g) * 2 - 1).to(dtype) for k in n_in]
    ts = [(torch.rand(40, k, generator=g) * 2 - 1).to(dtype) for k in n_out]
    bank = MLPBank(n_in, n_out, hidden=100, tau=tau, seed=4).to(dtype)
    ref = copy.deepcopy(bank)
    rng, rng_ref = np.random.default_rng(1), np.random.default_rng(1)
    bank.fit(xs, ts, iterations, 16, 0.05, rng)
    torch_fit(ref.w1.data, ref.w2.data, tau, xs, ts, iterations, 16, 0.05, rng_ref)
    assert rng.bit_generator.state == rng_ref.bit_generator.state  # the same minibatch draws
    torch.testing.assert_close(bank.w1, ref.w1, rtol=0, atol=1e-6)
    torch.testing.assert_close(bank.w2, ref.w2, rtol=0, atol=1e-6)
    # A loss sums over 100 hidden units, so float32 weights 3e-7 apart give losses 1e-5 apart (relative).
    assert bank.mse(xs, ts) == pytest.approx(ref.mse(xs, ts), rel=1e-6 if dtype == torch.float64 else 2e-5)
    assert not torch.equal(bank.w1, MLPBank(n_in, n_out, hidden=100, tau=tau, seed=4).w1.to(dtype))  # it trained


def test_initial_weights_are_the_torch_draws():
    """Same seed, same weights as before the numba kernel: w1 then w2 uniform from one torch generator."""
    bank = MLPBank([4, 3], [2, 1], hidden=5, init_range=0.5, seed=7)
    g = torch.Generator().manual_seed(7)
    w1 = (torch.rand(2, 5, 5, generator=g) * 2 - 1) * 0.5
    w2 = (torch.rand(2, 6, 2, generator=g) * 2 - 1) * 0.5
    w1[1, 3], w2[1, :, 1] = 0.0, 0.0
    assert torch.equal(bank.w1, w1) and torch.equal(bank.w2, w2)


@pytest.mark.parametrize("tau", [1.0, 0.7])
def test_manual_gradients_match_autograd(tau):
    torch.manual_seed(0)
    n_in, n_out, count, batch = [4, 3], [2, 1], 20, 5
    bank = MLPBank(n_in, n_out, hidden=7, tau=tau, init_range=1.0, seed=3)
    xs = [torch.rand(count, k) * 2 - 1 for k in n_in]
    ts = [torch.rand(count, k) * 2 - 1 for k in n_out]
    w1, w2 = bank.w1.detach().clone(), bank.w2.detach().clone()
    idx = torch.from_numpy(np.random.default_rng(9).integers(0, count, batch))
    bank.fit(xs, ts, iterations=1, batch_size=batch, eta=0.05, rng=np.random.default_rng(9))
    for k in range(2):
        e1, e2 = autograd_step(w1[k], w2[k], xs[k][idx], ts[k][idx], 0.05, tau, n_in[k], n_out[k])
        # Rows/columns of padding are not part of network k; they must stay zero.
        torch.testing.assert_close(bank.w1[k, : n_in[k]], e1[: n_in[k]])
        torch.testing.assert_close(bank.w1[k, -1], e1[-1])
        torch.testing.assert_close(bank.w2[k, :, : n_out[k]], e2[:, : n_out[k]])
    assert torch.all(bank.w1[1, 3] == 0) and torch.all(bank.w2[1, :, 1:] == 0)


def test_padded_networks_train_as_if_alone():
    torch.manual_seed(1)
    xs = [torch.rand(30, 4) * 2 - 1, torch.rand(30, 2) * 2 - 1]
    ts = [torch.rand(30, 1), torch.rand(30, 3)]
    both = MLPBank([4, 2], [1, 3], hidden=9, seed=5)
    alone = MLPBank([2], [3], hidden=9, seed=5)
    alone.w1.data[0] = both.w1.data[1, [0, 1, 4]]
    alone.w2.data[0] = both.w2.data[1]
    both.fit(xs, ts, 50, 4, 0.05, np.random.default_rng(2))
    alone.fit(xs[1:], ts[1:], 50, 4, 0.05, np.random.default_rng(2))
    torch.testing.assert_close(both(1, xs[1]), alone(0, xs[1]))


def test_weights_start_uniform_in_init_range():
    bank = MLPBank([4, 4], [2, 2], hidden=100, init_range=0.3, seed=0)
    w = torch.cat([bank.w1.flatten(), bank.w2.flatten()])
    assert w.abs().max() <= 0.3 and w.abs().max() > 0.29
    assert abs(float(w.mean())) < 0.02


def test_psi_learns_a_known_linear_map():
    """ds = J u on a 320x240 state range; after training Psi inverts J to a small error."""
    rng = np.random.default_rng(0)
    jac = np.array([[3.0, 1.0], [-0.5, 2.5]])  # pixels per degree
    s = rng.uniform([0, 0], [320, 240], (400, 2))
    u = rng.uniform(-5, 5, (400, 2))
    models = SensorimotorModels([0, 0], [320, 240], [-5, -5], [5, 5], NetworkConfig(), seed=1)
    st, ut = rng.uniform([0, 0], [320, 240], (200, 2)), rng.uniform(-5, 5, (200, 2))
    before = np.linalg.norm(models.control(st, ut @ jac.T) - ut, axis=1).mean()
    models.fit(s, u, u @ jac.T, iterations=6000, rng=rng)
    err_u = np.linalg.norm(models.control(st, ut @ jac.T) - ut, axis=1).mean()
    err_s = np.linalg.norm(models.predict(st, ut) - ut @ jac.T, axis=1).mean()
    assert before > 5.0
    assert err_u < 0.4  # degrees, of commands spanning +-5
    assert err_s < 2.5  # pixels, of steps up to 20
    one = models.control(st[0], ut[0] @ jac.T)
    assert one.shape == (2,)


def _few_saturating_samples():
    """Seven fixation-like samples (4-D pixel state, 3 eye commands): too few to average out the curvature."""
    rng = np.random.default_rng(3)
    s = rng.uniform([60, 150, 200, 150], [300, 240, 320, 240], (7, 4))
    u = rng.uniform(-5, 5, (7, 3))
    ds = u @ rng.uniform(-5, 5, (3, 4))
    return s, u, ds


def _models(**net):
    return SensorimotorModels([0] * 4, [320, 240] * 2, [-5] * 3, [5] * 3, NetworkConfig(**net), seed=2)


def test_a_diverging_fit_is_redone_at_a_lower_rate():
    s, u, ds = _few_saturating_samples()
    diverging = _models(eta=4.0, divergence_retries=0)
    before = {k: v.clone() for k, v in diverging.bank.state_dict().items()}
    assert diverging.fit(s, u, ds, 2000, np.random.default_rng(0)) == 0.0  # diverged, nothing kept
    assert all(torch.equal(before[k], v) for k, v in diverging.bank.state_dict().items())

    guarded = _models(eta=4.0, divergence_retries=8)
    loss0 = guarded.losses(s, u, ds)
    eta = guarded.fit(s, u, ds, 2000, np.random.default_rng(0))
    assert 0.0 < eta < 4.0
    assert all(bool(torch.isfinite(w).all()) for w in guarded.bank.parameters())
    loss = guarded.losses(s, u, ds)
    assert loss["phi"] < loss0["phi"] and loss["psi"] < loss0["psi"]


def test_a_stable_fit_keeps_the_configured_rate():
    s, u, ds = _few_saturating_samples()
    assert _models(eta=0.01).fit(s, u, ds, 500, np.random.default_rng(0)) == 0.01
