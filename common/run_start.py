"""The body of a run's ``control/start`` message, checked before any service acts on it."""

from __future__ import annotations

MAX_SAMPLES = 10**8  # no run is longer (11.6 days at 100 Hz): a bound for sample indices before n is known


def start_problem(body: dict) -> str | None:
    """What is wrong with a start message's body (None: its n, t0_ns and Ts are usable): ``n`` a whole number of
    samples in 1..MAX_SAMPLES, ``t0_ns`` a non-negative Unix time in ns, ``Ts`` the wall period in (0, 3600) s."""
    n, t0, Ts = body.get("n"), body.get("t0_ns", 0), body.get("Ts", 1.0)
    if type(n) is not int or not 0 < n <= MAX_SAMPLES:
        return f"start message with a bad sample count n={n!r}"
    if type(t0) is not int or t0 < 0:
        return f"start message with a bad t0_ns={t0!r}"
    if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not 0 < Ts < 3600:
        return f"start message with a bad Ts={Ts!r}"
    return None
