"""Which fast path covers a configuration: :func:`fast_paths` decides it for every fast path of the package.

A fast path computes what the scalar path computes, bit for bit (each is tested against it), for many runs or
plants at once. Each covers only some configurations:

===============  ===================================================================================================
``plant``        :mod:`twinsync.plant.batch` and :mod:`twinsync.plant.batch_loop` (B local loops at once): the ideal
                 servo (``plant.servo_tau`` 0), no plant faults, no dither, no drawn initial state, the ``pid``
                 controller.
``link``         the link's fates drawn at once (:mod:`twinsync.link.schedule`, the fleet proxy's
                 :mod:`twinsync.nodes.fleet_proxy_node`): a fixed delay with independent loss and nothing else -- no
                 jitter, duplication, corruption, reordering, rate, outage or flapping; fewer packets in flight than
                 the queue limit (then the link's generator draws one uniform per packet, lost if below ``loss``, and
                 every other stream is unused) -- with one delay for all the runs.
``batch_twin``   :mod:`twinsync.twins.batch` (whole traces at once, :mod:`twinsync.studies.montecarlo`): an
                 architecture registered with ``batch`` (:mod:`twinsync.twins.names`); one that copies the local
                 controller, with the ``pid`` controller only (the batch copies that one). The study also needs
                 each run's packets in order and its samples within the twins' value checks, which it reads off the
                 drawn schedule and trace; no drawn initial state (the batch twins' prior is the fixed one's).
``online_twin``  :mod:`twinsync.twins.online` (a fleet's twins tick by tick: the fleet twin process, the sharded
                 fleet's only core): one architecture, registered with ``online``, honest knowledge, no drawn
                 initial state, on links the
                 ``link`` path covers (so every plant's packets arrive in order).
===============  ===================================================================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property

from twinsync.config import RunConfig


class FastPaths:
    """Per fast path (module docstring), None where it covers every run of ``cfgs``, else why not (one phrase);
    each decided when first read. ``arch``: the twin architecture (None: each run's ``twin.arch``)."""

    def __init__(self, cfgs: tuple[RunConfig, ...], arch: str | None = None) -> None:
        if not cfgs:
            raise ValueError("fast paths of no run")
        self.cfgs = cfgs
        self.arch = arch

    @cached_property
    def archs(self) -> tuple[str, ...]:
        """Each run's twin architecture (canonical names)."""
        if self.arch is None:
            return tuple(c.twin.arch for c in self.cfgs)
        from twinsync.twins.names import resolve

        return (resolve(self.arch),) * len(self.cfgs)

    @cached_property
    def plant(self) -> str | None:
        for c in self.cfgs:
            if c.plant.servo_tau > 0:
                return "a servo lag (plant.servo_tau)"
            if c.faults:
                return "plant faults"
            if c.scenario.dither != 0:
                return "a dither"
            if c.scenario.initial_state.distribution != "fixed":
                return "a drawn initial state"
            if c.controller.structure != "pid":
                return f"the {c.controller.structure} controller"
        return None

    @cached_property
    def link(self) -> str | None:
        delays = set()
        for c in self.cfgs:
            p = c.network.link()
            for present, what in ((p.jitter_s != 0, "jitter"), (p.loss_model != "random", f"{p.loss_model} loss"),
                                  (p.loss_correlation != 0, "correlated loss"), (p.duplicate != 0, "duplication"),
                                  (p.corrupt != 0, "corruption"), (p.reorder != 0, "reordering"),
                                  (p.rate_bps != 0, "a rate"), (bool(p.outages), "outages"),
                                  (p.flap_period_s != 0, "flapping"),
                                  (not p.delay_s / c.plant.Ts + 2 < p.limit, "more packets in flight than its limit")):
                if present:
                    return f"a link with {what}"
            delays.add(p.delay_s)
        return None if len(delays) == 1 else "links of different delays"

    @cached_property
    def batch_twin(self) -> str | None:
        from twinsync.twins.names import ARCHITECTURES

        for c, arch in zip(self.cfgs, self.archs, strict=True):
            a = ARCHITECTURES[arch]
            if c.scenario.initial_state.distribution != "fixed":
                return "a drawn initial state"
            if not a.batch:
                return f"{arch} has no batch form"
            if a.copies_controller and c.controller.structure != "pid":
                return f"{arch} copies the {c.controller.structure} controller (the batch copies pid only)"
        return None

    @cached_property
    def online_twin(self) -> str | None:
        from twinsync.twins.names import ARCHITECTURES

        if len(set(self.archs)) > 1:
            return "more than one architecture"
        if not ARCHITECTURES[self.archs[0]].online:
            return f"{self.archs[0]} has no online form"
        if (knowledge := next((c.twin.knowledge for c in self.cfgs if c.twin.knowledge != "honest"), None)):
            return f"{knowledge} knowledge"
        if any(c.scenario.initial_state.distribution != "fixed" for c in self.cfgs):
            return "a drawn initial state"
        return self.link


def fast_paths(cfgs: RunConfig | Sequence[RunConfig], arch: str | None = None) -> FastPaths:
    """Which fast paths cover the runs ``cfgs`` together (one run, or a fleet's plants) with the twin ``arch``
    (default: each run's ``twin.arch``): :class:`FastPaths`."""
    return FastPaths((cfgs,) if isinstance(cfgs, RunConfig) else tuple(cfgs), arch)


def online_needs() -> str:
    """What the online twin core covers, in words (the sharded fleet's one-line refusals)."""
    from twinsync.twins.names import ARCHITECTURES

    names = " or ".join(a.name for a in ARCHITECTURES.values() if a.online)
    return f"honest {names} twins on fixed-delay, random-loss links with one delay"


__all__ = ["FastPaths", "fast_paths", "online_needs"]
