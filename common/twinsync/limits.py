"""What a consumer of samples accepts: the physical limits of a run and the sample-index window of each stream.

Every consumer (the proxy on the uplink, the twin on delivered packets, the evaluator on truth, twin output,
uplink, link fates and the cloud stream) checks each well-formed sample against the run's :class:`Limits`
(from the configuration: ``[plant]`` and ``[limits]``) and against the :class:`StreamWindow` of the stream it
follows. A refusal is a short reason code (:data:`REASONS`) and a one-line text; nothing of the consumer's state
changes. The codes are ours (a fixed vocabulary), so counting and logging them by reason stays bounded whatever
arrives.

Reasons:

* ``non-finite``: a value is NaN or infinite (a payload cannot carry them; a core fed directly can).
* ``out-of-range``: a position beyond ``beam_multiple`` beam half-lengths, an input beyond the saturation, a
  velocity, delay or count no run produces.
* ``bad-time``: t is not k Ts (within ``limits.t_tolerance``).
* ``negative-index``: k < 0.
* ``future``: k more than W beyond the newest index accepted on the stream (a genuine stream advances one sample
  at a time; W = ``twin.window``).
* ``too-old``: k more than W before the newest index accepted.
* ``duplicate``: an index already accepted on the stream (the first copy wins).
* ``conflict``: an index already accepted on the stream, again with other contents (the first wins): two
  genuine-looking messages of one sample -- an authenticated sender that sent twice, or a forger with the secret.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from twinsync.config import LimitsConfig, PlantConfig, TwinConfig

if TYPE_CHECKING:
    from twinsync.config import RunConfig

RESUME_SILENCE_S = 1.0  # s: a stream silent this long may resume further on (a restarted service, an edge's gap)
REASONS = ("non-finite", "out-of-range", "bad-time", "negative-index", "future", "too-old", "duplicate", "conflict")


class Refusal(str):
    """A refusal's one-line text (a ``str``), with its reason ``code`` (one of :data:`REASONS`, or another short
    code of ours) and the sample index concerned (``k``, None if none)."""

    code: str
    k: int | None

    def __new__(cls, code: str, text: str, k: int | None = None) -> Refusal:
        obj = super().__new__(cls, text)
        obj.code, obj.k = code, k
        return obj


@dataclass(frozen=True)
class Limits:
    """The values a sample of this run may carry (see the module docstring); all in SI units. The defaults are the
    default configuration's (:meth:`of_parts`)."""

    y_max: float = LimitsConfig.beam_multiple * PlantConfig.L / 2  # m: largest |position|
    u_max: float = PlantConfig.theta_max + LimitsConfig.u_tolerance  # rad: largest |input|
    rdot_max: float = LimitsConfig.rdot_max  # m/s: largest |true velocity|
    delay_max: float = LimitsConfig.delay_max  # s: largest link delay
    Ts: float = PlantConfig.Ts  # s: sample period
    t_tol: float = LimitsConfig.t_tolerance  # s: largest |t - k Ts|
    window: int = TwinConfig.window  # samples: W of every stream's window

    @classmethod
    def of(cls, cfg: RunConfig) -> Limits:
        """The limits of a run."""
        return cls.of_parts(cfg.plant, cfg.limits, cfg.twin.window)

    @classmethod
    def of_parts(cls, plant: PlantConfig, limits: LimitsConfig, window: int) -> Limits:
        return cls(y_max=limits.beam_multiple * plant.L / 2, u_max=plant.theta_max + limits.u_tolerance,
                   rdot_max=limits.rdot_max, delay_max=limits.delay_max, Ts=plant.Ts, t_tol=limits.t_tolerance,
                   window=int(window))

    @classmethod
    def widest(cls, cfgs) -> Limits:
        """One set of limits for a fleet's plants (one sample period): each bound the widest of theirs."""
        each = [cls.of(c) for c in cfgs]
        return cls(y_max=max(x.y_max for x in each), u_max=max(x.u_max for x in each),
                   rdot_max=max(x.rdot_max for x in each), delay_max=max(x.delay_max for x in each), Ts=each[0].Ts,
                   t_tol=max(x.t_tol for x in each), window=max(x.window for x in each))

    def values(self, k: int, t: float, u: float | None = None, y: float | None = None,
               **positions: float | None) -> Refusal | None:
        """Why a sample (k, t, input u rad, measured y m, more positions in m by name) cannot be genuine, or None.
        The index window is the stream's (:class:`StreamWindow`)."""
        y_max = self.y_max  # the common case first: everything in range (so finite: NaN compares False), t on k Ts
        if ((u is None or abs(u) <= self.u_max) and (y is None or abs(y) <= y_max)
                and abs(t - k * self.Ts) <= self.t_tol):
            for v in positions.values():
                if v is not None and not abs(v) <= y_max:
                    break
            else:
                return None
        named = {"u": u, "y": y, **positions}
        for name, v in named.items():
            if v is not None and not math.isfinite(v):
                return Refusal("non-finite", f"{name}={v} is not finite", k)
        if u is not None and abs(u) > self.u_max:
            return Refusal("out-of-range", f"input u={u:g} rad beyond the saturation {self.u_max:g} rad", k)
        for name, v in named.items():
            if name != "u" and v is not None and abs(v) > self.y_max:
                return Refusal("out-of-range", f"position {name}={v:g} m beyond {self.y_max:g} m", k)
        if not (math.isfinite(t) and abs(t - k * self.Ts) <= self.t_tol):
            return Refusal("bad-time", f"t={t:g} s is not k Ts = {k * self.Ts:g} s (k={k})", k)
        return None

    def columns(self, k, t, u=None, y=None, **positions) -> Refusal | None:
        """:meth:`values` over a fleet's columns at once (array-likes of shape (N,); ``k`` and ``t`` one tick's, or a
        column each, e.g. the packets of a cloud frame): why they cannot be genuine, naming the first entry
        concerned, or None."""
        import numpy as np

        named = {name: np.asarray(v, dtype=float) for name, v in {"u": u, "y": y, **positions}.items() if v is not None}
        ks = np.asarray(k, dtype=float)
        kof = (lambda i: int(k)) if ks.ndim == 0 else (lambda i: int(k[i]))  # noqa: E731
        for name, v in named.items():
            if (bad := ~np.isfinite(v)).any():
                i = int(np.argmax(bad))
                return Refusal("non-finite", f"{name}[{i}]={v[i]} is not finite", kof(i))
        if "u" in named and (bad := np.abs(named["u"]) > self.u_max).any():
            i = int(np.argmax(bad))
            return Refusal("out-of-range", f"input u[{i}]={named['u'][i]:g} rad beyond the saturation "
                                           f"{self.u_max:g} rad", kof(i))
        for name, v in named.items():
            if name != "u" and (bad := np.abs(v) > self.y_max).any():
                i = int(np.argmax(bad))
                return Refusal("out-of-range", f"position {name}[{i}]={v[i]:g} m beyond {self.y_max:g} m", kof(i))
        with np.errstate(invalid="ignore", over="ignore"):
            bad = ~(np.abs(np.asarray(t, dtype=float) - ks * self.Ts) <= self.t_tol)
        if bad.any():
            i = int(np.argmax(bad)) if bad.ndim else 0
            ti = float(np.asarray(t, dtype=float).reshape(-1)[i] if np.ndim(t) else t)
            return Refusal("bad-time", f"t={ti:g} s is not k Ts = {kof(i) * self.Ts:g} s (k={kof(i)})", kof(i))
        return None

    def velocity(self, k: int, rdot: float) -> Refusal | None:
        """Why a true velocity (m/s) cannot be genuine, or None."""
        if not (math.isfinite(rdot) and abs(rdot) <= self.rdot_max):
            return Refusal("out-of-range", f"velocity rdot={rdot:g} m/s beyond {self.rdot_max:g} m/s", k)
        return None


class StreamWindow:
    """The sample indices a consumer accepts of one stream: k in [newest - W, newest + W] (newest: the newest
    index accepted so far, -1 before the first), each once. Memory: the indices within the window only (and, with
    ``same``, the message each was accepted with).

    ``same(first, again)``: whether a second message of an index carries the first one's contents (its data, not
    its send time); one that does not is a ``conflict``, not a ``duplicate``. A consumer that joins a stream
    part-way (a restart) calls :meth:`resync` with an index it trusts."""

    def __init__(self, window: int, name: str = "sample", same: Callable[[Any, Any], bool] | None = None) -> None:
        self.window = int(window)
        self.name = name
        self.newest = -1
        self._same = same
        self._seen: dict[int, Any] = {}  # index -> the message it was taken with (None: not given)

    def problem(self, k: int, follow: int | None = None, msg: Any = None) -> Refusal | None:
        """Why k (of ``msg``, for a conflict) cannot be taken now (None: it can); nothing changes. ``follow``: the
        newest index of the stream this one follows (a twin's output follows the plant's truth): the window reaches
        W beyond the newer of the two, so a stream that resumes after a gap (a restarted service) is taken back at
        once."""
        if k < 0:
            return Refusal("negative-index", f"{self.name} index k={k} is negative", k)
        if k > (top := max(self.newest, -1 if follow is None else follow)) + self.window:
            return Refusal("future", f"{self.name} index k={k} beyond the window (newest {top}, "
                                     f"W {self.window})", k)
        if k < self.newest - self.window:
            return Refusal("too-old", f"{self.name} index k={k} before the window (newest {self.newest}, "
                                      f"W {self.window})", k)
        if k in self._seen:
            first = self._seen[k]
            if msg is not None and first is not None and self._same is not None and not self._same(first, msg):
                return Refusal("conflict", f"{self.name} index k={k} again, with other contents than the first", k)
            return Refusal("duplicate", f"duplicate {self.name} index k={k}", k)
        return None

    def take(self, k: int, msg: Any = None) -> None:
        """Record k (of ``msg``) as accepted (after :meth:`problem` said it can be)."""
        self._seen[k] = msg
        if k > self.newest:
            self.newest = k
            if len(self._seen) > 2 * self.window + 2:  # amortised: prune below the window
                cut = self.newest - self.window
                self._seen = {s: m for s, m in self._seen.items() if s >= cut}

    def take_range(self, a: int, b: int, msgs: list | None = None) -> None:
        """:meth:`take` of each k in [a, b] (of ``msgs[k - a]``; a > :attr:`newest`, b - a <= W: each could be taken
        in turn): the same window (the indices before newest - W it may keep or drop were never consulted again)."""
        seen = self._seen
        seen.update(zip(range(a, b + 1), msgs, strict=True) if msgs is not None else dict.fromkeys(range(a, b + 1)))
        self.newest = b
        if len(seen) > 2 * self.window + 2:
            cut = b - self.window
            self._seen = {s: m for s, m in seen.items() if s >= cut}

    def admit(self, k: int, msg: Any = None) -> Refusal | None:
        """:meth:`problem`, and :meth:`take` if there is none."""
        why = self.problem(k, None, msg)
        if why is None:
            self.take(k, msg)
        return why

    def resync(self, k: int) -> None:
        """Follow the stream from index k on (e.g. after a restart): the window moves there."""
        self.newest = int(k)
        self._seen = {s: m for s, m in self._seen.items() if s >= self.newest - self.window}

    def __len__(self) -> int:
        """Indices held (bounded by about 2 W + 2)."""
        return len(self._seen)


__all__ = ["Limits", "REASONS", "RESUME_SILENCE_S", "Refusal", "StreamWindow"]
