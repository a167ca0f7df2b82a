"""Log times on the sample grid, for lockstep and exported logs."""

from __future__ import annotations

from twinsync.wire.messages import (
    AlarmEvent,
    CloudFrame,
    Control,
    ErrorSample,
    FaultEvent,
    LinkEvent,
    NetChange,
    Rejection,
    TruthSample,
    TwinSample,
    UplinkSample,
)

#: Lockstep (and exported) logs are stamped on the sample grid, log_time = t0 + k Ts + the stage's offset (ns),
#: so a 50 s run spans 50 s in Foxglove and log-time order is the lockstep order (the wall-clock time a message
#: was received is its publish_time).
STAGE_OFFSET_NS: dict[type, int] = {UplinkSample: 0, TruthSample: 0, LinkEvent: 50_000, CloudFrame: 100_000,
                                    TwinSample: 200_000, ErrorSample: 250_000, AlarmEvent: 260_000, FaultEvent: 270_000,
                                    NetChange: 40_000, Control: 0, Rejection: 0}


def sample_time_ns(msg, t0_ns: int, Ts: float) -> int | None:
    """A message's place on the sample grid (ns), None for one without a sample index (control; a rejection: its
    k is what was refused, possibly far from the run)."""
    cls = type(msg)  # (the wire's classes have no subclasses; a Struct class's isinstance costs more)
    if cls is Rejection:
        return None
    k = msg.tick if cls is CloudFrame else getattr(msg, "k", None)
    return None if k is None else t0_ns + round(k * Ts * 1e9) + STAGE_OFFSET_NS[type(msg)]


__all__ = ["STAGE_OFFSET_NS", "sample_time_ns"]
