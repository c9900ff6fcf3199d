"""The paper's three-layer MLP (eq. 13-14), and a task's forward model Phi and inverse model Psi.

`y_k = sum_j wo_jk f(sum_i wh_ij x_i + wh_0j) + wo_0k` with `f(v) = tanh(v / tau)`, weights drawn
uniformly from `[-init_range, init_range]`, trained by plain (minibatch) gradient descent on
`0.5 * |y - t|^2` at rate eta.

Speed matters (a paper-sized run is 200,000 iterations for each network): a torch iteration is
op overhead, not arithmetic (about 150 kFLOP for Phi and Psi), so training runs in one numba
kernel per network and chunk of iterations, with the gradients written by hand. The networks of a
task are kept as one `MLPBank` (weights stacked along a leading axis, zero-padded to the widest
network) for checkpoints and prediction; a padded input is always 0 and a padded output's weights
start at 0 and are never trained, so padding changes nothing.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch
from numba import njit
from numpy.typing import ArrayLike

from confsm.config import NetworkConfig

_CHUNK = 1000  # iterations whose minibatch indices are drawn in one call (the call sizes fix the RNG stream)

# reassoc/contract let LLVM vectorise the sums and use FMA; no nnan/ninf, so a diverging fit still ends non-finite.
# error_model="numpy" drops the ZeroDivisionError branch, which keeps a division from vectorising.
_JIT = {"cache": True, "nogil": True, "fastmath": {"reassoc", "contract"}, "error_model": "numpy"}

log = logging.getLogger(__name__)

_EXPM1 = tuple(1 / math.factorial(k) for k in range(9, 0, -1))  # Taylor coefficients of expm1, highest first


@njit(**_JIT)
def _tanh(v: float) -> float:
    """tanh by plain float64 arithmetic, so that a loop over it vectorises (numba's np.tanh is a scalar libm call).

    expm1(2v) is a Taylor series at 2v / 64, doubled back six times by expm1(2a) = expm1(a) (expm1(a) + 2); then
    tanh(v) = expm1(2v) / (expm1(2v) + 2). Rounded to float32 it is within 0.5 ulp (torch's tanh: 0.57 ulp).
    """
    if v > 9.5:  # tanh rounds to +-1 in float32 beyond; comparisons, not min/max, so that NaN stays NaN
        v = 9.5
    elif v < -9.5:
        v = -9.5
    z = v * (2.0 / 64.0)
    p = 0.0
    for c in _EXPM1:
        p = p * z + c
    e = p * z
    for _ in range(6):
        e = e * (e + 2.0)
    return e / (e + 2.0)


# The two steps below are inlined into `_sgd` (numba IR), so that they compile there, unrolled, as if written out.
@njit(inline="always", **_JIT)
def _add_outer(w: np.ndarray, a: float, x: np.ndarray, y: np.ndarray, n_x: tuple, batch: tuple) -> None:
    """`w[p, j] += a * sum_r x[r, p] y[r, j]` for the `len(n_x)` columns of `x`, every column of `y` and the
    `len(batch)` rows: a layer's weight step from its inputs and output errors (sizes as in `_sgd`)."""
    for p in range(len(n_x)):
        for j in range(y.shape[1]):
            acc = x[0, p] * y[0, j]
            for r in range(1, len(batch)):
                acc += x[r, p] * y[r, j]
            w[p, j] += a * acc


@njit(inline="always", **_JIT)
def _add_sums(w: np.ndarray, a: float, y: np.ndarray, batch: tuple) -> None:
    """`w[j] += a * sum_r y[r, j]` over the `len(batch)` rows: a layer's bias step."""
    for j in range(y.shape[1]):
        acc = y[0, j]
        for r in range(1, len(batch)):
            acc += y[r, j]
        w[j] += a * acc


@njit(**_JIT)
def _sgd(
    w1: np.ndarray,
    w2: np.ndarray,
    x: np.ndarray,
    t: np.ndarray,
    idx: np.ndarray,
    lr1: float,
    lr2: float,
    inv_tau: float,
    n_in: tuple,
    n_out: tuple,
    batch: tuple,
) -> None:
    """`len(idx) // len(batch)` gradient steps of one network, in place; step i trains on rows `idx[i*b:(i+1)*b]`.

    `w1` is `(n_in + 1) x hidden` and `w2` is `n_out x (hidden + 1)` (the output layer transposed, so that every
    inner loop runs along the hidden units), biases last; `x` and `t` hold all samples. The sizes come as tuple
    lengths so that numba compiles the loops over inputs, outputs and batch rows with constant trip counts (then
    unrolled) and only the loops over hidden units remain, vectorised.
    """
    ni, no, b, hd = len(n_in), len(n_out), len(batch), w1.shape[1]
    real = w1.dtype.type  # float32 in use; float64 runs the same steps (the tests compare those with torch)
    one, a1, a2, s = real(1.0), real(lr1), real(lr2), real(inv_tau)
    xb = np.empty((b, ni), w1.dtype)
    h = np.empty((b, hd), w1.dtype)
    h_flat = h.reshape(b * hd)
    e = np.empty((b, no), w1.dtype)
    dv = np.empty((b, hd), w1.dtype)
    for i in range(idx.shape[0] // b):
        rows = idx[i * b : (i + 1) * b]
        for r in range(b):
            for q in range(ni):
                xb[r, q] = x[rows[r], q]
        for r in range(b):
            for j in range(hd):
                acc = w1[ni, j]
                for q in range(ni):
                    acc += xb[r, q] * w1[q, j]
                h[r, j] = acc * s
        for j in range(b * hd):  # one flat loop: rows of 100 would spend more on loop remainders than on tanh
            h_flat[j] = _tanh(h_flat[j])
        for r in range(b):
            for o in range(no):
                acc = w2[o, hd]
                for j in range(hd):
                    acc += h[r, j] * w2[o, j]
                e[r, o] = acc - t[rows[r], o]  # the output error
        for r in range(b):  # back through the old output weights, then tanh' = 1 - h^2
            for j in range(hd):
                acc = e[r, 0] * w2[0, j]
                for o in range(1, no):
                    acc += e[r, o] * w2[o, j]
                dv[r, j] = acc * (one - h[r, j] * h[r, j])
        _add_outer(w2, a2, e, h, n_out, batch)
        _add_sums(w2[:, hd], a2, e, batch)
        _add_outer(w1, a1, xb, dv, n_in, batch)
        _add_sums(w1[ni], a1, dv, batch)


class MLPBank(torch.nn.Module):
    """`n` independent three-layer MLPs of one hidden size, trained on the same minibatches.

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
        The weights' dtype is kept (float32; a float64 bank trains in float64).
        """
        count = xs[0].shape[0]
        if iterations <= 0 or count == 0:
            return
        w1, w2 = self.w1.data.numpy(), self.w2.data.numpy()  # views: written back below
        nets = []
        for k, (x, t) in enumerate(zip(xs, ts, strict=True)):
            ni, no = self.n_in[k], self.n_out[k]
            nets.append(
                (
                    np.concatenate([w1[k, :ni], w1[k, -1:]]),  # without the padded inputs
                    np.ascontiguousarray(w2[k, :, :no].T),
                    np.ascontiguousarray(x.numpy(), dtype=w1.dtype),
                    np.ascontiguousarray(t.numpy(), dtype=w1.dtype),
                    (0,) * ni,
                    (0,) * no,
                )
            )
        lr2 = -eta / batch_size
        lr1 = lr2 / self.tau  # d tanh(v / tau) / dv carries 1 / tau
        batch = (0,) * batch_size
        done = 0
        while done < iterations:
            m = min(_CHUNK, iterations - done)
            idx = rng.integers(0, count, m * batch_size)
            for net_w1, net_w2, x, t, n_in, n_out in nets:
                _sgd(net_w1, net_w2, x, t, idx, lr1, lr2, 1.0 / self.tau, n_in, n_out, batch)
            done += m
        for k, (net_w1, net_w2, *_) in enumerate(nets):
            ni, no = self.n_in[k], self.n_out[k]
            w1[k, :ni], w1[k, -1] = net_w1[:ni], net_w1[-1]
            w2[k, :, :no] = net_w2.T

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
Bounds = tuple[ArrayLike, ArrayLike]  # (low, high), one value per dimension


def model_scalers(state: Bounds, motor: Bounds, net: NetworkConfig) -> tuple[Scaler, Scaler, Scaler]:
    """The scalers of s (the state range), u (the command box) and ds (+-`net.ds_fraction` of the state span)."""
    state_low, state_high = np.asarray(state[0], float), np.asarray(state[1], float)
    half = net.ds_fraction * (state_high - state_low)
    return Scaler(state_low, state_high), Scaler(*motor), Scaler(-half, half)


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
        self.s, self.u, self.ds = model_scalers((state_low, state_high), (motor_low, motor_high), net)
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
        return fit_with_retries(self.bank, self.net, *self._data(s, u, ds), iterations, rng)

    def losses(self, s: np.ndarray, u: np.ndarray, ds: np.ndarray) -> dict[str, float]:
        """Mean squared error on the given samples, in normalised units."""
        phi, psi = self.bank.mse(*self._data(s, u, ds))
        return {"phi": phi, "psi": psi}


def fit_with_retries(
    bank: MLPBank, net: NetworkConfig, xs: list, ts: list, iterations: int, rng: np.random.Generator
) -> float:
    """Fit `bank` at `net.eta`; a fit that diverges is undone and redone at half the rate, up to
    `net.divergence_retries` times. Returns the eta used (0.0: every try diverged, weights unchanged)."""
    eta, n = net.eta, len(xs[0])
    before = {k: v.clone() for k, v in bank.state_dict().items()}
    for attempt in range(net.divergence_retries + 1):
        bank.fit(xs, ts, iterations, net.batch_size, eta, rng)
        if all(bool(torch.isfinite(w).all()) for w in bank.parameters()):
            return eta
        bank.load_state_dict(before)
        if attempt < net.divergence_retries:
            log.warning("training diverged at eta %g on %d samples: retrying at eta %g", eta, n, eta / 2)
            eta /= 2
    log.warning("training diverged %d times on %d samples: weights left unchanged", attempt + 1, n)
    return 0.0
