"""A twin's fault detector: a model-consistency test on the identified model's one-step innovations, beside the
sync alarm (:mod:`twinsync.monitor.health`).

The innovations are those of the identified model's Kalman filter on what arrives (the honest (q, r) of
:func:`~twinsync.twins.noise_model.noise_from_model`, or the plant's under ``oracle``), folded in sample order: a
gap is bridged predict-only with the last input held, a packet older than the newest folded one is not used (each
sample is tested once; the filter starts diffuse at the first, as the honest Kalman twin). For an honest ``kalman``
and ``kalman-nowcast`` this filter *is* the twin's own (the same model, (q, r), start and gap rule: the same
innovations on packets in order; the twin re-filters a late packet, the test does not). I, III and III+ have no
covariance, and the UKF's innovations are of its own gain-estimating model (a gain fault moves its estimate, not
its innovations), so this filter runs beside them on the same packets. It reads nothing of the plant but what
arrives. Under the model the whitened innovation is white standard normal::

    nu_k = y_k - C x_k|k-1,   S_k = C P_k|k-1 C' + r,   z_k = nu_k / sqrt(S_k) ~ N(0, 1),   z_k^2 = NIS_k

Three one-sided CUSUMs of log-likelihood ratios on z (page's test), the mean shifted by +-``shift`` standard
deviations and the variance by ``var_ratio`` (the NIS)::

    g+_k = max(0, g+ + shift z - shift^2 / 2)          g-_k likewise with -z
    gv_k = max(0, gv + (1 - 1/var_ratio) z^2 / 2 - ln(var_ratio) / 2)
    fault raised when max(g+, g-, gv) > h;  cleared (the sums restarted) when all three are back at 0

The threshold from a stated false-alarm rate, not tuned: a CUSUM of log-likelihood ratios has a mean run to a false
alarm of at least e^h samples (Lorden 1971), so three of them false-alarm at most 3 e^-h per sample, and a rate of
``alpha`` per hour at a sample time Ts needs h = ln(3 * 3600 / (Ts alpha)) (:func:`threshold_for`): 0.1 per hour
at 10 ms is h = 16.2 (the ``[twin] fault_threshold`` default). A change of the innovations' mean by d standard
deviations (d > shift / 2) is raised within about h / (shift d - shift^2 / 2) samples (:func:`detection_samples`).

Pure and per twin instance: :class:`FaultDetector` (``observe`` a delivered packet, ``fault`` after it);
:func:`cusum_batch`, the same test over B innovation sequences at once (the same arithmetic: :func:`cusum_step`);
:func:`fault_batch`, B detectors over whole in-order runs (the Monte Carlo's).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from twinsync.twins import PRIOR_VELOCITY_VAR
from twinsync.twins import linear2 as lin
from twinsync.twins.gate import MAX_ABS

if TYPE_CHECKING:
    from twinsync.twins import TwinContext

SHIFT = 0.5  # the mean shift the CUSUMs are tuned to, innovation standard deviations
VAR_RATIO = 2.0  # the variance ratio the NIS CUSUM is tuned to
N_CUSUMS = 3


def threshold_for(rate_per_hour: float, Ts: float) -> float:
    """The CUSUM threshold h whose false alarms are at most ``rate_per_hour`` (1/h) at a sample time ``Ts`` (s)."""
    return math.log(N_CUSUMS * 3600.0 / (Ts * rate_per_hour))


def detection_samples(h: float, d: float, shift: float = SHIFT) -> float:
    """Samples the mean CUSUM takes on average to pass h once the innovations' mean moved by d standard deviations
    (the drift shift d - shift^2 / 2 per sample; Wald's identity, the overshoot left out)."""
    return h / (shift * d - shift * shift / 2.0)


def cusum_constants(shift: float = SHIFT, var_ratio: float = VAR_RATIO) -> tuple[float, float, float, float]:
    """(shift, shift^2 / 2, (1 - 1/var_ratio) / 2, ln(var_ratio) / 2): the constants of :func:`cusum_step`."""
    return shift, 0.5 * shift * shift, 0.5 * (1.0 - 1.0 / var_ratio), 0.5 * math.log(var_ratio)


def cusum_step(g: tuple, z, c: tuple[float, float, float, float], mx=np.maximum) -> tuple:
    """One sample of the three CUSUMs (module docstring): ``g`` = (g+, g-, gv), ``z`` the whitened innovation,
    ``c`` :func:`cusum_constants`; arrays with ``mx`` = np.maximum, floats with the builtin max (the same values)."""
    gp, gm, gv = g
    shift, half, a, b = c
    return mx(0.0, gp + shift * z - half), mx(0.0, gm - shift * z - half), mx(0.0, gv + a * z * z - b)


def cusum_batch(z: np.ndarray, h, shift: float = SHIFT, var_ratio: float = VAR_RATIO
                ) -> tuple[np.ndarray, np.ndarray]:
    """The test over B sequences of whitened innovations ``z`` (B, n; NaN: no innovation at that sample) with the
    threshold h (one, or one per sequence): the statistic max(g+, g-, gv) and the fault flag per sample, (B, n)."""
    b, n = z.shape
    c = cusum_constants(shift, var_ratio)
    g = (np.zeros(b), np.zeros(b), np.zeros(b))
    up = np.zeros(b, bool)
    stat, flag = np.zeros((b, n)), np.zeros((b, n), bool)
    for j in range(n):
        zj = z[:, j]
        have = ~np.isnan(zj)
        new = cusum_step(g, np.where(have, zj, 0.0), c)
        g = tuple(np.where(have, a, c) for a, c in zip(new, g, strict=True))
        top = np.maximum(np.maximum(g[0], g[1]), g[2])
        up = np.where(have, np.where(top > h, True, np.where(top == 0.0, False, up)), up)
        stat[:, j], flag[:, j] = top, up
    return stat, flag


def fault_batch(detectors: list[FaultDetector], y: np.ndarray, u: np.ndarray, arrival: np.ndarray) -> np.ndarray:
    """The fault flag per run and tick (B, n) of B detectors (fresh, read for their constants) on the samples
    ``y``, ``u`` (B, n) of in-order schedules (each sample's arrival tick, -1: never): the scalar detector's
    filter over the sample indices (a prediction with the input held at each, the update where received; the first
    received one starts it), the CUSUMs on its innovations, and at tick k the flag after the newest sample received
    by then -- the same operations, elementwise."""
    from twinsync.twins.batch import newest_received

    b, n = y.shape
    m = lin.Coeffs.stack([d.m for d in detectors])
    q, r = np.array([d.q for d in detectors]), np.array([d.r for d in detectors])
    zeros = np.zeros(b)
    st: lin.State = (zeros,) * 6
    started, u_hold = np.zeros(b, bool), zeros
    rec = arrival >= 0
    z = np.full((b, n), np.nan)
    for j in range(n):
        x0, x1, p00, p01, p10, p11 = pred = lin.predict(st, u_hold - m.u0, m, q)
        yj, go = y[:, j], rec[:, j]
        sv = m.c0 * (p00 * m.c0 + p01 * m.c1) + m.c1 * (p10 * m.c0 + p11 * m.c1) + r
        z[:, j] = np.where(go & started, (yj - (m.c0 * x0 + m.c1 * x1)) / np.sqrt(sv), np.nan)
        start = (yj, zeros, r, zeros, zeros, np.full(b, PRIOR_VELOCITY_VAR))
        st = tuple(np.where(started, np.where(go, a, c), np.where(go, s0, s)) for a, c, s0, s
                   in zip(lin.update(pred, yj, m, r), pred, start, st, strict=True))
        started = started | go
        u_hold = np.where(go, u[:, j], u_hold)
    d0 = detectors[0]
    _, flag = cusum_batch(z, np.array([d.h for d in detectors]), d0.shift, d0.var_ratio)
    newest = newest_received(arrival)
    return np.where(newest >= 0, flag[np.arange(b)[:, None], np.maximum(newest, 0)], False)


class FaultDetector:
    """The fault test of one twin (module docstring): the identified model ``m`` (:class:`~twinsync.twins.linear2.
    Coeffs`) with noise (q (m/s)^2, r m^2), the threshold h."""

    def __init__(self, m: lin.Coeffs, q: float, r: float, threshold: float, shift: float = SHIFT,
                 var_ratio: float = VAR_RATIO) -> None:
        if not threshold > 0:
            raise ValueError(f"the fault detector needs a positive threshold (got {threshold})")
        self.m, self.q, self.r = m, float(q), float(r)
        self.h, self.shift, self.var_ratio = float(threshold), float(shift), float(var_ratio)
        self._c, self._k = m.floats(), cusum_constants(self.shift, self.var_ratio)
        self._s: lin.State | None = None  # the posterior of the newest folded sample
        self._last = -1  # its index
        self._u = 0.0  # its input, rad
        self.g: tuple = (0.0, 0.0, 0.0)
        self.fault = False
        self.skipped = 0  # packets older than the newest folded one (not tested)

    @classmethod
    def of_context(cls, ctx: TwinContext, threshold: float, noise_fit=None) -> FaultDetector:
        """The detector of a twin with context ``ctx``: the identified model, (q, r) as the Kalman twin's."""
        if ctx.oracle:
            q, r = ctx.noise.process_var, ctx.noise.measurement_var
        else:
            from twinsync.twins.noise_model import noise_fit_of

            fit = noise_fit if noise_fit is not None else noise_fit_of(ctx)
            q, r = fit.q, fit.r
        return cls(lin.Coeffs.of(ctx.model), q, r, threshold)

    def observe(self, k: int, u: float, y: float) -> float | None:
        """A delivered sample k (input u rad, measurement y m): fold it if newer than the newest, and test its
        whitened innovation (returned; None: not tested)."""
        if not (abs(y) <= MAX_ABS and abs(u) <= MAX_ABS):
            return None
        if self._s is None:
            self._s, self._last, self._u = (y, 0.0, self.r, 0.0, 0.0, PRIOR_VELOCITY_VAR), k, u
            return None
        if k <= self._last:
            self.skipped += 1
            return None
        c, r = self._c, self.r
        st = lin.predict_steps(self._s, k - self._last, self._u - self.m.u0, c, self.q)
        x0, x1, p00, p01, p10, p11 = st
        c0, c1 = c[6], c[7]
        z = (y - (c0 * x0 + c1 * x1)) / math.sqrt(c0 * (p00 * c0 + p01 * c1) + c1 * (p10 * c0 + p11 * c1) + r)
        self._s, self._last, self._u = lin.update(st, y, self.m, r), k, u
        self.g = cusum_step(self.g, z, self._k, max)
        top = max(self.g)
        if top > self.h:
            self.fault = True
        elif top == 0.0:
            self.fault = False
        return z


__all__ = ["FaultDetector", "N_CUSUMS", "SHIFT", "VAR_RATIO", "cusum_batch", "cusum_constants", "cusum_step",
           "detection_samples", "fault_batch", "threshold_for"]
