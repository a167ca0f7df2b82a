"""The OPC UA edge's core, transport-free: the signals and their units, and the stamping of a server's values into
a run's samples (k, t) from their source timestamps, with what is missing counted and never invented.

A sample k is every configured node's value with one source timestamp ``t0 + k Ts`` (``t0``: the first good
value's source timestamp; the simulated plant's server writes every variable of sample k with its sample time).
``k = round((ts - t0) / Ts)``; a timestamp more than ``jitter`` Ts off its grid point is refused (``jitter``), as
is one at or before the last sample published (``stale``: a repeat, a replay after a reconnect), a value whose
status is not Good (``bad-status``) and one without a source timestamp (``no-timestamp``). A sample is final once
every node has a value at or after it (each node's values come in order) or ``window`` later samples wait; a final
sample with every value is published, one without is not. Samples never published are ``gap`` (counted as the
next one is published, and at the end of the run).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

#: UNECE Recommendation 20 codes (OPC UA EUInformation: UnitId = the code's three ASCII bytes, big-endian)
UNITS = {"MTR": "m", "C81": "rad", "MTS": "m/s"}
UNIT_NS_URI = "http://www.opcfoundation.org/UA/units/un/cefact"

#: signal -> (its UNECE unit code, None: a Boolean) in the run's units (TruthSample / UplinkSample's fields)
SIGNALS: dict[str, str | None] = {"u": "C81", "y": "MTR", "r": "MTR", "rdot": "MTS", "setpoint": "MTR",
                                  "off_beam": None}
UPLINK = ("u", "y")
TRUTH = ("r", "rdot", "setpoint", "off_beam")  # with u and y: a TruthSample


def unit_id(code: str) -> int:
    """The EUInformation UnitId of a UNECE code (``"MTR"`` -> 5067858)."""
    return int.from_bytes(code.encode("ascii").rjust(4, b"\0"), "big")


def unit_problem(signal: str, got_unit_id: int | None, is_bool: bool, is_number: bool) -> str | None:
    """Why a node cannot carry ``signal`` (its data type or its EngineeringUnits' UnitId), None if it can."""
    code = SIGNALS[signal]
    if code is None:
        return None if is_bool else "is not a Boolean"
    if not is_number:
        return "is not a Double or Float"
    if got_unit_id is None:
        return f"has no EngineeringUnits (expected {code}, {UNITS[code]})"
    if got_unit_id != unit_id(code):
        got = got_unit_id.to_bytes(4, "big").lstrip(b"\0").decode("ascii", "replace")
        return f"is in {got!r} (UnitId {got_unit_id}), not {code} ({UNITS[code]})"
    return None


@dataclass(frozen=True)
class Stamped:
    """One sample of the server, stamped: index k, time t = k Ts (s since the run's start), its values by signal
    (u rad, y m, ...) and its source timestamp (Unix ns)."""

    k: int
    t: float
    values: dict[str, float | bool]
    source_ns: int


@dataclass
class Stamper:
    """Values of ``signals`` in, complete samples out, in order (module docstring). ``Ts``: the plant's period, s;
    ``jitter``: the timestamp tolerance, a fraction of Ts (< 0.5); ``counts``: what was refused or missing, by
    reason."""

    Ts: float
    signals: tuple[str, ...] = UPLINK
    jitter: float = 0.25
    window: int = 64
    t0_ns: int | None = None
    last: int = -1  # the last k published
    published: int = 0
    counts: Counter = field(default_factory=Counter)
    _pending: dict[int, dict[str, float | bool]] = field(default_factory=dict)
    _seen: dict[str, int] = field(default_factory=dict)  # per signal, the newest k it had a value (or status) for

    def __post_init__(self) -> None:
        if not 0 < self.jitter < 0.5:
            raise ValueError(f"jitter must be a fraction of Ts in (0, 0.5) (got {self.jitter})")

    def k_of(self, source_ns: int) -> int | None:
        """The sample index of a source timestamp (None: off the grid by more than the jitter); the first one
        sets t0."""
        if self.t0_ns is None:
            self.t0_ns = source_ns
        x = (source_ns - self.t0_ns) / (self.Ts * 1e9)
        k = round(x)
        return k if abs(x - k) <= self.jitter else None

    def offer(self, signal: str, value: float | bool, source_ns: int | None, good: bool = True) -> list[Stamped]:
        """One value of ``signal`` (its status Good or not); the samples it makes final and complete."""
        if not good and self.t0_ns is None:
            return []  # before the first good value (e.g. BadWaitingForInitialData): nothing is missing yet
        if source_ns is None:
            self.counts["no-timestamp"] += 1
            return []
        k = self.k_of(source_ns)
        if k is None:
            self.counts["jitter"] += 1
            return []
        if k <= self.last or k <= self._seen.get(signal, -1):
            self.counts["stale"] += 1
            return []
        self._seen[signal] = k
        if good:
            self._pending.setdefault(k, {})[signal] = value
        else:
            self.counts["bad-status"] += 1
        return self._release()

    def _release(self) -> list[Stamped]:
        out = []
        while self._pending:
            k = min(self._pending)
            if not (all(self._seen.get(s, -1) >= k for s in self.signals) or len(self._pending) > self.window):
                break
            values = self._pending.pop(k)
            if len(values) == len(self.signals):
                self.counts["gap"] += k - self.last - 1
                self.last, self.published = k, self.published + 1
                out.append(Stamped(k, k * self.Ts, values, self.t0_ns + round(k * self.Ts * 1e9)))
        return out

    def finish(self, n: int) -> None:
        """The run's end at ``n`` samples: what waits is dropped, the samples never published counted as gaps."""
        self._pending.clear()
        self.counts["gap"] += max(0, n - 1 - self.last)
        self.last = max(self.last, n - 1)

    def summary(self) -> str:
        """``"published 500 samples; missing: gap 3, bad-status 3"`` (the refusals and gaps by reason)."""
        missing = ", ".join(f"{why} {n}" for why, n in sorted(self.counts.items()) if n)
        return f"published {self.published} samples" + (f"; missing: {missing}" if missing else "; none missing")


__all__ = ["SIGNALS", "TRUTH", "UNITS", "UNIT_NS_URI", "UPLINK", "Stamped", "Stamper", "unit_id", "unit_problem"]
