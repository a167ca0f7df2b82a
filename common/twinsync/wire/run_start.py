"""The body of a run's ``control/start`` message, checked before any service acts on it."""

from __future__ import annotations

MAX_SAMPLES = 10**8  # no run is longer (11.6 days at 100 Hz): a bound for sample indices before n is known


def start_problem(body: object) -> str | None:
    """What is wrong with a start message's body (None: it is a :class:`twinsync.wire.messages.StartBody`, so its n,
    t0_ns and Ts are usable): ``n`` a whole number of samples in 1..MAX_SAMPLES, ``t0_ns`` a non-negative Unix
    time in ns, ``Ts`` the wall period in (0, 3600) s, every other field of the right type, none unknown."""
    from twinsync.wire.messages import Control, WireError, control_body

    if not isinstance(body, dict):
        return f"start message whose body is not a JSON object ({type(body).__name__})"
    try:
        control_body(Control("", "start", body))
    except WireError as exc:
        return f"start message with a bad body ({str(exc).removeprefix('control start body: ')})"
    return None


__all__ = ["MAX_SAMPLES", "start_problem"]
