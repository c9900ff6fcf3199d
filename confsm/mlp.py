"""The paper's three-layer MLP (eq. 13-14), and a task's forward model Phi and inverse model Psi.

`y_k = sum_j wo_jk f(sum_i wh_ij x_i + wh_0j) + wo_0k` with `f(v) = tanh(v / tau)`, weights drawn
uniformly from `[-init_range, init_range]`, trained by plain (minibatch) gradient descent on
`0.5 * |y - t|^2` at rate eta.

Speed matters (a paper-sized run is 200,000 iterations for each network), so the networks of a
task are kept as one `MLPBank`: their weights are stacked along a leading axis, all are trained
in one batched matrix product per layer, and gradients are written by hand under `no_grad`
with in-place updates (about 8 small torch ops per iteration for both networks). Networks with
fewer inputs or outputs than the widest are zero-padded: a padded input is always 0 and a
padded output's weights start at 0 and get zero gradient, so padding changes nothing.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from confsm.config import NetworkConfig

_CHUNK = 1000  # iterations whose minibatches are gathered at once (bounds memory)

log = logging.getLogger(__name__)


class MLPBank(torch.nn.Module):
    """`n` independent three-layer MLPs of one hidden size, trained together.

    `w1[k]` is `(max_in + 1) x hidden` and `w2[k]` is `(hidden + 1) x max_out`; the last row of
    each is the bias (`wh_0j`, `wo_0k`).
    """

    def __init__(
        self,
        n_in: list[int],
        n_out: list[int],
        hidden: int = 100,
        tau: float = 1.0,
        init_range: float = 1.0,
        seed: int = 0,
    ):
        super().__init__()
        self.n_in, self.n_out, self.hidden, self.tau = list(n_in), list(n_out), hidden, tau
        n, mi, mo = len(n_in), max(n_in), max(n_out)
        g = torch.Generator().manual_seed(seed)
        w1 = (torch.rand(n, mi + 1, hidden, generator=g) * 2 - 1) * init_range
        w2 = (torch.rand(n, hidden + 1, mo, generator=g) * 2 - 1) * init_range
        for k in range(n):
            w1[k, n_in[k] : mi] = 0.0  # padded inputs
            w2[k, :, n_out[k] :] = 0.0  # padded outputs
        self.w1 = torch.nn.Parameter(w1, requires_grad=False)
        self.w2 = torch.nn.Parameter(w2, requires_grad=False)

    @torch.no_grad()
    def forward(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Network `k` on inputs `x` (`batch x n_in[k]`)."""
        w1, w2, ni = self.w1[k], self.w2[k], self.n_in[k]
        h = torch.tanh((x @ w1[:ni] + w1[-1]) / self.tau)
        return (h @ w2[:-1] + w2[-1])[:, : self.n_out[k]]

    def _pack(self, xs: list[torch.Tensor], ts: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Stack per-network data as `n x N x (max_in + 1)` inputs (ones column last) and targets."""
        n, count = len(xs), xs[0].shape[0]
        x = torch.zeros(n, count, self.w1.shape[1])
        t = torch.zeros(n, count, self.w2.shape[2])
        for k in range(n):
            x[k, :, : self.n_in[k]] = xs[k]
            t[k, :, : self.n_out[k]] = ts[k]
        x[:, :, -1] = 1.0
        return x, t

    @torch.no_grad()
    def fit(
        self,
        xs: list[torch.Tensor],
        ts: list[torch.Tensor],
        iterations: int,
        batch_size: int,
        eta: float,
        rng: np.random.Generator,
    ) -> None:
        """`iterations` steps of minibatch gradient descent; network `k` maps `xs[k]` to `ts[k]`.

        All networks see the same minibatch indices, drawn uniformly with replacement from the
        `N` samples; the gradient is the batch mean, so `eta` keeps its per-sample meaning.
        """
        count = xs[0].shape[0]
        if iterations <= 0 or count == 0:
            return
        x_all, t_all = self._pack(xs, ts)
        n, b, hd = len(xs), batch_size, self.hidden
        w1, w2 = self.w1.data, self.w2.data
        h_aug = torch.ones(n, b, hd + 1)  # hidden activations with the bias input 1 last
        h, h_t = h_aug[:, :, :hd], h_aug.transpose(1, 2)
        w2_t = w2[:, :hd, :].transpose(1, 2)  # a view: follows the in-place updates
        pre, y, dh = torch.empty(n, b, hd), torch.empty(n, b, w2.shape[2]), torch.empty(n, b, hd)
        lr2 = -eta / b
        lr1 = lr2 / self.tau
        inv_tau = 1.0 / self.tau
        tanh_backward = torch.ops.aten.tanh_backward
        done = 0
        while done < iterations:
            m = min(_CHUNK, iterations - done)
            idx = torch.from_numpy(rng.integers(0, count, m * b))
            xb = x_all[:, idx].view(n, m, b, -1).permute(1, 0, 2, 3).contiguous()
            xb_t = xb.transpose(2, 3).contiguous()
            tb = t_all[:, idx].view(n, m, b, -1).permute(1, 0, 2, 3).contiguous()
            for i in range(m):
                torch.bmm(xb[i], w1, out=pre)
                if inv_tau != 1.0:
                    pre.mul_(inv_tau)
                torch.tanh(pre, out=h)
                torch.bmm(h_aug, w2, out=y)
                y.sub_(tb[i])  # now the output error
                torch.bmm(y, w2_t, out=dh)  # back through the old output weights
                dv = tanh_backward(dh, h)
                w2.baddbmm_(h_t, y, alpha=lr2)
                w1.baddbmm_(xb_t[i], dv, alpha=lr1)
            done += m

    @torch.no_grad()
    def mse(self, xs: list[torch.Tensor], ts: list[torch.Tensor]) -> list[float]:
        """Mean over samples of `|y - t|^2` for each network."""
        return [
            float(((self(k, x) - t) ** 2).sum(1).mean()) if len(x) else float("nan")
            for k, (x, t) in enumerate(zip(xs, ts, strict=True))
        ]


class Scaler:
    """Affine map of a declared range `[low, high]` onto `[-1, 1]`, per dimension."""

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low, self.high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        self._half = (self.high - self.low) / 2
        self._mid = (self.high + self.low) / 2

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=float) - self._mid) / self._half

    def from_unit(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=float) * self._half + self._mid


PHI, PSI = 0, 1


class SensorimotorModels:
    """Phi (eq. 5: ds = Phi(s, u)) and Psi (eq. 6: u = Psi(s, ds)) for one task, in raw units.

    Inputs and targets are normalised from declared ranges: s from the task's state range,
    u from the motor range times the gain, ds from +-ds_fraction of the state span.
    """

    def __init__(
        self,
        state_low: np.ndarray,
        state_high: np.ndarray,
        motor_low: np.ndarray,
        motor_high: np.ndarray,
        net: NetworkConfig,
        seed: int = 0,
    ):
        state_low, state_high = np.asarray(state_low, float), np.asarray(state_high, float)
        half = net.ds_fraction * (state_high - state_low)
        self.s, self.u, self.ds = Scaler(state_low, state_high), Scaler(motor_low, motor_high), Scaler(-half, half)
        ns, nm = len(state_low), len(motor_low)
        self.net = net
        self.bank = MLPBank([ns + nm, 2 * ns], [ns, nm], net.hidden, net.tau, net.init_range, seed)

    def _run(self, k: int, a: np.ndarray, b: np.ndarray, sa: Scaler, sb: Scaler, out: Scaler) -> np.ndarray:
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        x = torch.from_numpy(np.concatenate([sa.to_unit(a), sb.to_unit(b)], 1).astype(np.float32))
        return out.from_unit(self.bank(k, x).numpy().astype(float))

    def predict(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Phi: predicted state change for commands `u` from states `s` (rows, or one vector)."""
        y = self._run(PHI, s, u, self.s, self.u, self.ds)
        return y[0] if np.ndim(s) == 1 else y

    def control(self, s: np.ndarray, ds: np.ndarray) -> np.ndarray:
        """Psi: the command expected to change the state by `ds` from `s`."""
        y = self._run(PSI, s, ds, self.s, self.ds, self.u)
        return y[0] if np.ndim(s) == 1 else y

    def _data(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray) -> tuple[list, list]:
        def t(*parts):
            return torch.from_numpy(np.concatenate(parts, 1).astype(np.float32))

        zs, zu, zds = self.s.to_unit(s), self.u.to_unit(u), self.ds.to_unit(ds)
        return [t(zs, zu), t(zs, zds)], [t(zds), t(zu)]

    def fit(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray, iterations: int, rng: np.random.Generator) -> float:
        """Train Phi on (s, u) -> ds and Psi on (s, ds) -> u, minibatches from all rows; returns the eta used.

        The paper's eta sits at the edge of stability for plain gradient descent on 100 tanh units:
        when most units saturate (a handful of samples, e.g. a fixation that saw the hand 7 times),
        the output layer's step exceeds 2 / curvature and the weights blow up to NaN. Such a fit is
        undone and redone from the same weights at half the rate, up to `net.divergence_retries`
        times (the minibatch draws continue; a fit that still diverges leaves the weights as they were).
        """
        xs, ts = self._data(s, u, ds)
        eta = self.net.eta
        before = {k: v.clone() for k, v in self.bank.state_dict().items()}
        for attempt in range(self.net.divergence_retries + 1):
            self.bank.fit(xs, ts, iterations, self.net.batch_size, eta, rng)
            if all(bool(torch.isfinite(w).all()) for w in self.bank.parameters()):
                return eta
            self.bank.load_state_dict(before)
            if attempt < self.net.divergence_retries:
                log.warning("training diverged at eta %g on %d samples: retrying at eta %g", eta, len(s), eta / 2)
                eta /= 2
        log.warning("training diverged %d times on %d samples: weights left unchanged", attempt + 1, len(s))
        return 0.0

    def losses(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray) -> dict[str, float]:
        """Mean squared error on the given samples, in normalised units."""
        phi, psi = self.bank.mse(*self._data(s, u, ds))
        return {"phi": phi, "psi": psi}
