"""A twin's health: a test on its error against what it receives, and an alarm when it loses sync.

Every architecture is tested the same way, from what the cloud has: the twin's own outputs and the packets that
arrive. For a received sample k the residual is the measurement minus what the twin showed for that sample::

    rho_k = y_k - y'_k = e_k + v_k        e_k: the true sync error r_k - y'_k;  v_k ~ N(0, R): sensor noise

(y'_k is the output of tick k, computed before sample k arrived unless the link has no delay: a genuine test of
the twin, whatever its architecture). Over the residuals of the last second of samples (``window_s``, the
window of the settling rule, :func:`twinsync.scoring.metrics.resync_time`) the mean estimates the sync error and its
noise is known::

    e^      = | mean(rho) |                             the estimated sync error over the window, m
    sigma_m = sqrt(R / n)                               its noise standard deviation, n residuals in the window
    b       = band * | mean(y') |                       the in-sync band of the metrics (2 % of the position)

    alarm raised   when  e^ > b + z sigma_m             (n >= min_fraction of a full window)
    alarm cleared  when  e^ <= b                        (hysteresis of z sigma_m)
    health         =  e^ / (b + z sigma_m)              >= 1 raises the alarm

The mean, not the mean square, because losing sync is a drift (an offset that grows over seconds), and the mean
sees an offset against sqrt(R / n) where the mean square sees it against R sqrt(2 / n): with the paper's 3.2 cm
sensor noise, 1 s of samples resolves a 1.3 cm offset at z = 4 against ~3.5 cm. z = 4: where the band vanishes
(a ball near 0 m) and the twin is in sync, a window exceeds z sigma_m with probability 2 Phi(-4) = 6e-5, and
windows 1 s apart are independent, so ~0.2 false alarms per hour at worst; at the paper's 1 m the band adds
2 cm = 6 sigma_m more. R is the twin's own: the measurement-noise variance of the identified noise model
(:func:`~twinsync.twins.noise_model.noise_from_model`, honest) or the plant's (oracle).

Hostile packets cannot raise or mask an alarm: a non-finite or absurd value (beyond
:data:`~twinsync.twins.gate.MAX_ABS`) and a second copy of a sample are ignored and counted in ``rejected``, and a
residual counts at most ``clip`` sensor standard deviations (5: 16 cm for the paper's sensor), so one bad
sample moves e^ by at most clip sqrt(R) / n. The band comes from the twin's own outputs, never from a received
value. A sample the twin never showed (older than the outputs kept, or from beyond its next tick) has no
residual. Without a residual in the last window (an outage) the health is None and the alarm keeps its state:
the twin cannot tell.

Pure and per twin instance: :class:`SyncMonitor` is fed by :class:`twinsync.nodes.TwinNode` (``observe`` for a
delivered packet, ``output`` for each tick), steppable one sample at a time.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from typing import NamedTuple

from twinsync.scoring.metrics import SYNC_BAND
from twinsync.twins.gate import MAX_ABS

WINDOW_S = 1.0  # s of samples the test averages over (the settling rule's window)
Z = 4.0  # standard deviations of the window mean beyond the band that raise the alarm
CLIP = 5.0  # a residual counts at most this many sensor standard deviations
MIN_FRACTION = 0.5  # the test needs this share of a full window of residuals
_new = tuple.__new__  # a named tuple with every field given, without its __new__'s Python call (hot path)


class Health(NamedTuple):
    """The health of a twin at one tick: ``health`` (e^ / threshold, None without enough residuals), ``sync_est``
    (e^, m, None likewise) and ``alarm`` (raised: the twin has lost sync); a
    :class:`~twinsync.monitor.forms.HealthOut`."""

    health: float | None
    sync_est: float | None
    alarm: bool


class SyncMonitor:
    """The sync test of one twin (module docstring), the reference :class:`~twinsync.monitor.forms.SyncTest`.
    ``r_var`` the sensor-noise variance R (m^2), ``Ts`` the sample time (s); ``keep`` how many past outputs to keep
    for residuals (at least the window)."""

    def __init__(self, r_var: float, Ts: float, window_s: float = WINDOW_S, band: float = SYNC_BAND, z: float = Z,
                 clip: float = CLIP, min_fraction: float = MIN_FRACTION, keep: int = 0) -> None:
        if not (r_var > 0 and math.isfinite(r_var)):
            raise ValueError(f"the sync monitor needs a positive sensor-noise variance (got {r_var})")
        self.r_var, self.band, self.z = float(r_var), float(band), float(z)
        self.n_window = max(1, round(window_s / Ts))  # samples in a full window
        self.min_n = max(1, math.ceil(min_fraction * self.n_window))
        self.limit = clip * math.sqrt(self.r_var)  # m, the largest residual that counts
        self.keep = max(int(keep), self.n_window)
        self._out: dict[int, float] = {}  # tick k -> y'_k (the last ``keep`` ticks)
        self._pending: dict[int, float] = {}  # received before the twin showed them: k -> y_k
        self._res: dict[int, tuple[float, float]] = {}  # k -> (clipped residual, y'_k) in the window
        self._heap: list[int] = []  # the window's sample indices, oldest first
        self._sum_r = self._sum_y = 0.0
        self.next_k = 0  # the next tick to output
        self.newest = -1  # newest sample with a residual
        self.alarm = False
        self.rejected: Counter[str] = Counter()

    @classmethod
    def of_context(cls, ctx, noise_fit=None, **kw) -> SyncMonitor:
        """The monitor of a twin with :class:`~twinsync.twins.TwinContext` ``ctx``: R from the identified noise
        model (honest; the model's innovations variance if no (q, r) fits it) or the plant's (oracle).
        ``noise_fit``: the model's :func:`~twinsync.twins.noise_model.noise_from_model`, if already known."""
        if ctx.oracle:
            r_var = ctx.noise.measurement_var
        elif noise_fit is not None:
            r_var = noise_fit.r
        else:
            from twinsync.twins.noise_model import noise_fit_of

            try:
                r_var = noise_fit_of(ctx).r
            except ValueError:
                r_var = float(ctx.model.noise_var)
        return cls(r_var, ctx.model.Ts, keep=kw.pop("keep", ctx.settings.window + 1), **kw)

    # ---- input ---------------------------------------------------------------------------------------------
    def observe(self, k: int, y: float) -> None:
        """A delivered sample k with measurement y (m)."""
        if not abs(y) <= MAX_ABS:  # (NaN and infinities too: MAX_ABS is finite)
            self.rejected["bad-value"] += 1
        elif k in self._res or k in self._pending:
            self.rejected["duplicate"] += 1
        elif k >= self.next_k:
            if k > self.next_k + self.keep:
                self.rejected["future"] += 1
            else:
                self._pending[k] = y
        elif k in self._out:
            self._add(k, y - self._out[k], self._out[k])
        else:
            self.rejected["too-old"] += 1

    def resume(self, k: int) -> None:
        """The twin joins at tick ``k`` (restarted): packets from k on count, earlier ones are too old."""
        self.next_k = max(self.next_k, int(k))

    def output(self, k: int, y_twin: float) -> Health:
        """The twin showed y'_k (m) at tick k; the health after it."""
        out = self._out
        out[k] = y_twin
        out.pop(k - self.keep, None)
        self.next_k = k + 1
        if (y := self._pending.pop(k, None)) is not None:
            self._add(k, y - y_twin, y_twin)
        return self.status(k)

    def _add(self, k: int, residual: float, y_twin: float) -> None:
        limit = self.limit
        r = -limit if -limit > residual else residual  # min(max(residual, -limit), limit), without the calls
        if limit < r:
            r = limit
        self._res[k] = (r, y_twin)
        heapq.heappush(self._heap, k)
        self._sum_r += r
        self._sum_y += y_twin
        if k > self.newest:
            self.newest = k

    # ---- the test ------------------------------------------------------------------------------------------
    def status(self, tick: int) -> Health:
        """Expire residuals older than a window before the newest, then test (module docstring)."""
        oldest = self.newest - self.n_window
        heap = self._heap
        while heap and heap[0] <= oldest:
            r, y = self._res.pop(heapq.heappop(heap))
            self._sum_r -= r
            self._sum_y -= y
        n = len(self._res)
        if n < self.min_n or self.newest <= tick - self.keep:  # too few residuals, or none recent: cannot tell
            return _new(Health, (None, None, self.alarm))
        est = abs(self._sum_r / n)
        b = self.band * abs(self._sum_y / n)
        threshold = b + self.z * math.sqrt(self.r_var / n)
        if est > threshold:
            self.alarm = True
        elif est <= b:
            self.alarm = False
        return _new(Health, (est / threshold, est, self.alarm))


__all__ = ["CLIP", "Health", "MIN_FRACTION", "SyncMonitor", "WINDOW_S", "Z"]
