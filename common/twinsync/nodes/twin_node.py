"""The twin's core: feeds delivered packets to a twin and steps it once per cloud tick. Transport-free.

Lockstep: the shell hands over each cloud frame with :meth:`TwinNode.on_frame` (its packets are received,
then the twin steps to the frame's tick); frames must come strictly in tick order. Realtime: the shell
receives (:meth:`TwinNode.receive`) whatever arrives until :meth:`TwinNode.due`, then calls
:meth:`TwinNode.tick` with the current time, which records the tick's lateness.

A delivered packet that carries a CRC (``crc``, :func:`twinsync.link.netem.sample_crc`) is checked first: one that
fails it was corrupted on the link, and is counted in ``corrupt`` and dropped before the twin or the monitor
sees it (a corrupt value within the plausible range would otherwise pass every other check). A packet outside
the run's physical limits (:class:`twinsync.limits.Limits`: |y|, |u|, t = k Ts), with a negative index or one
more than ``window`` beyond the next tick (which would make ``newest`` jump) is
counted in ``rejected`` by reason and dropped likewise; the twin's own gate then checks its index
(:mod:`twinsync.twins.gate`), and :meth:`TwinNode.gate_refusals` hands its refusals on to be counted.

Real time, a twin behind its clock (stopped, then resumed: SIGSTOP/SIGCONT) catches up tick by tick on what
queued meanwhile: a frame that arrived for a tick more than ``window`` beyond the next one, which the plant has
sent by now (:meth:`TwinNode.early`), waits for the twin to get there instead of being refused as ``future``.

With a :class:`~twinsync.monitor.health.SyncMonitor` the node also tests each tick's health: every delivered packet
and every output go to the monitor, and each tick carries the health, the estimated sync error and the alarm. With a
:class:`~twinsync.monitor.fault.FaultDetector` every delivered packet also goes to the fault test, and each tick
carries its fault flag.

A twin that joins a run under way (restarted) starts at a later tick with :meth:`TwinNode.resume`: the twin is
stepped once to the tick before, with nothing received (its prior), so its packet checks and its monitor follow
from there; ``first_k`` is that tick and ``synced_k`` the first tick from which its own health test said it
was in sync (a health figure below 1, no alarm): the re-sync time it reports. With ``stale_after`` (ticks),
each tick says whether no packet has arrived for longer (``stale``: the output is a prediction only).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import replace
from typing import NamedTuple

from twinsync.config import TwinConfig
from twinsync.limits import Limits, Refusal
from twinsync.link.impairment import Packet
from twinsync.link.netem import sample_crc
from twinsync.monitor.fault import FaultDetector
from twinsync.monitor.health import SyncMonitor
from twinsync.nodes.clock import Clock, Lateness, Rejected
from twinsync.nodes.proxy_node import Sample
from twinsync.twins import Twin

MAX_PENDING_REFUSALS = 1000  # refusals kept for the shell between two drains (all are counted)
#: the twin's own refusals (twinsync.twins.gate) that are counted as refused messages; a packet too old or stale for
#: it is a late one (the link's delay, in the evaluator's link events), taken as far as the twin can use it
GATE_REFUSALS = ("non-finite", "out-of-range", "negative-index", "future", "duplicate", "conflict")
_new = tuple.__new__  # a named tuple with every field given, without its __new__'s Python call (hot path)


class TwinTick(NamedTuple):
    """One step of the twin: its output y'_k, the newest sample index it had (None if none yet), how late
    the tick ran (ns, realtime only) and, with a monitor, its health (:class:`~twinsync.monitor.health.Health`: the
    test statistic, the estimated sync error in m, both None while it cannot tell, and the alarm); with a detector,
    its fault flag. Immutable (a named tuple: one per tick); a :class:`~twinsync.twins.forms.TwinTickOut`."""

    k: int
    y: float
    newest: int | None
    late_ns: int | None = None
    health: float | None = None
    sync_est: float | None = None
    alarm: bool = False
    stale: bool = False
    fault: bool = False


class TwinNode:
    """A twin on a clock: ``k`` is the next tick to step, ``newest`` the newest sample index received."""

    def __init__(self, twin: Twin, clock: Clock, window: int = TwinConfig.window, monitor: SyncMonitor | None = None,
                 stale_after: int | None = None, limits: Limits | None = None,
                 detector: FaultDetector | None = None) -> None:
        self.twin = twin
        self.detector = detector
        self.stale_after = stale_after  # ticks without a packet after which the output is stale (None: never)
        self.first_k = 0  # the first tick this node stepped (later than 0 after resume)
        self.synced_k: int | None = None  # the first tick its health test said in sync
        self._rx_k: int | None = None  # the tick being assembled when the newest packet arrived
        self.limits = limits if limits is not None else replace(Limits(), Ts=getattr(clock, "Ts", Limits.Ts))
        self.rejected: Counter[str] = Counter()  # packets refused here (outside the limits), by reason
        self._refusals: list[Refusal] = []  # ... not yet handed to the shell (drain_refusals)
        self._gate_told: Counter[str] = Counter()  # the twin's gate's refusals handed on so far (gate_refusals)
        self.monitor = monitor
        self.clock = clock
        self.window = window  # lockstep: frames up to this many ticks ahead are held until their turn
        self._ahead: dict[int, tuple[Sample, ...]] = {}
        self.k = 0
        self.newest: int | None = None
        self.n: int | None = None
        self.received = 0
        self.corrupt = 0  # packets dropped: their CRC did not match (corrupted on the link)
        self.lateness: Lateness | None = None

    def start(self, n: int) -> None:
        """The run has ``n`` samples (the start message). Realtime: apply the start to the clock first; the
        lateness record is sized from its period."""
        self.n = int(n)
        if self.clock.realtime and self.lateness is None:
            self.lateness = self.clock.lateness()  # type: ignore[attr-defined]

    def resume(self, k: int) -> None:
        """Join a run under way at tick ``k`` (a restart): the twin is stepped to k - 1 on its prior alone (no
        packet), so its checks and its monitor take the packets of tick k on; nothing before k is output."""
        if k <= self.k:
            return
        if self.n is not None:
            k = min(k, self.n)
        self.twin.step(k - 1)
        if self.monitor is not None:
            self.monitor.resume(k)
        self.k = self.first_k = k

    @property
    def done(self) -> bool:
        """Every tick of the run is stepped (never before :meth:`start`)."""
        return self.n is not None and self.k >= self.n

    def receive(self, packets: Iterable[Sample]) -> None:
        """Feed delivered packets (anything with k, t, u, y, and optionally crc) to the twin, in the order given;
        a packet whose CRC does not match is counted in ``corrupt`` and dropped."""
        limits, twin, monitor, detector = self.limits, self.twin, self.monitor, self.detector
        y_max, u_max, Ts, t_tol = limits.y_max, limits.u_max, limits.Ts, limits.t_tol
        top = self.k + self.window
        for p in packets:
            k, t, u, y = p.k, p.t, p.u, p.y
            crc = getattr(p, "crc", None)
            if crc is not None and sample_crc(k, t, u, y) != crc:
                self.corrupt += 1
                continue
            # the common case without a call (where Limits.values finds nothing), else the reason
            if not (0 <= k <= top and abs(u) <= u_max and abs(y) <= y_max and abs(t - k * Ts) <= t_tol):
                why = (limits.values(k, t, u, y) if 0 <= k <= top
                       else Refusal("negative-index" if k < 0 else "future", f"delivered packet k={k} outside "
                                    f"0..{top}", k))
                if why is not None:  # neither the twin nor its monitor sees it
                    self.rejected[why.code] += 1
                    if len(self._refusals) < MAX_PENDING_REFUSALS:
                        self._refusals.append(why)
                    continue
            twin.receive(p if type(p) is Packet else _new(Packet, (k, t, u, y)))  # the twin is given the sample only
            if monitor is not None:
                monitor.observe(k, y)
            if detector is not None:
                detector.observe(k, u, y)
            newest = self.newest
            self.newest = k if newest is None or k > newest else newest
            self.received += 1
            self._rx_k = self.k

    def drain_refusals(self) -> list[Refusal]:
        """The packets refused since the last call (at most MAX_PENDING_REFUSALS of them; all are counted in
        ``rejected``), for the shell to count and report."""
        out, self._refusals = self._refusals, []
        return out

    def gate_refusals(self) -> list[tuple[str, int]]:
        """The twin's own refusals (its gate's ``rejected``, :mod:`twinsync.twins.gate`) of the reasons in
        :data:`GATE_REFUSALS` since the last call, as (reason, count): a replayed or duplicate packet, a conflict, a
        value or index it cannot take."""
        rejected = getattr(self.twin, "rejected", None)
        if not isinstance(rejected, Counter) or rejected.total() == self._gate_told.total():
            return []
        told, out = self._gate_told, []
        for reason, n in rejected.items():
            if n > told[reason]:
                if reason in GATE_REFUSALS:
                    out.append((reason, n - told[reason]))
                told[reason] = n
        return out

    def early(self, packets: Iterable[Sample], now_ns: int) -> bool:
        """Real time: whether a frame of ``packets`` is for a tick further than ``window`` beyond the next one
        that the plant has sent by ``now_ns`` (Unix ns; within ``window`` of its newest sample): a twin behind its
        clock takes it once it gets there. A packet beyond what the plant has sent is not early: it is refused."""
        top = max((p.k for p in packets), default=-1)
        if top <= self.k + self.window:
            return False
        return top <= self.clock.sample_at(now_ns) + self.window  # type: ignore[attr-defined]

    def due(self) -> int:
        """When the next tick is due (clock units)."""
        return self.clock.tick_due(self.k)

    def tick(self, now: int | None = None) -> TwinTick:
        """Step the twin to tick k with what it has received, and advance. With ``now`` (realtime), record how
        late the tick ran relative to :meth:`due`."""
        late = None
        if now is not None:
            late = now - self.due()
            if self.lateness is not None:
                self.lateness.record(late)
        k = self.k
        y = self.twin.step(k)
        stale = self.stale_after is not None and k - (self.first_k if self._rx_k is None else self._rx_k) \
            > self.stale_after
        monitor = self.monitor
        fault = self.detector is not None and self.detector.fault
        if monitor is None:
            out = _new(TwinTick, (k, y, self.newest, late, None, None, False, stale, fault))
        else:
            h = monitor.output(k, y)
            out = _new(TwinTick, (k, y, self.newest, late, h.health, h.sync_est, h.alarm, stale, fault))
            if self.synced_k is None and h.health is not None and h.health < 1 and not h.alarm:
                self.synced_k = k
        self.k = k + 1
        return out

    def on_frame(self, tick: int | None, packets: Iterable[Sample]) -> list[TwinTick] | Rejected:
        """Lockstep: one cloud frame; the ticks it lets the twin step (in order). A frame for the next tick is
        received and stepped, then any held frames that follow it. A frame ahead of the next tick (within
        ``window``) is held until its turn -- on a reliable link frames come in order, so one ahead is out of
        place, and stepping the ticks between empty would change the run. Refused without a step: a frame for
        a past tick, a second frame for a held tick, tick None, beyond the run's n, or beyond the window."""
        if tick is None or tick < self.k:
            return Rejected(Refusal("bad-frame", f"unexpected frame tick {tick} (next is {self.k})", tick))
        if self.n is not None and tick >= self.n:
            return Rejected(Refusal("bad-frame", f"unexpected frame tick {tick} (the run has {self.n} samples)", tick))
        if tick > self.k:
            if tick > self.k + self.window:
                return Rejected(Refusal("bad-frame", f"frame tick {tick} too far ahead (next is {self.k}, window "
                                                     f"{self.window})", tick))
            if tick in self._ahead:
                return Rejected(Refusal("duplicate", f"a second frame for tick {tick}", tick))
            self._ahead[tick] = tuple(packets)
            return []
        out = []
        ahead = self._ahead
        while True:
            self.receive(packets)
            out.append(self.tick())
            if not ahead or self.k not in ahead:
                return out
            packets = ahead.pop(self.k)


__all__ = ["GATE_REFUSALS", "MAX_PENDING_REFUSALS", "TwinNode", "TwinTick"]
