"""Rejections: what a service refused, counted by reason, told the evaluator in bounded, rate-limited messages.

A service that refuses a message counts it by (key, reason) (exactly) and publishes a
:class:`~twinsync.wire.messages.Rejection` on ``<prefix>/rejected/<service>`` for the first :data:`FIRST` of each, then
at most one every :data:`EVERY_S` seconds carrying the running count (:class:`RejectionLimiter`): a flood of
refused messages is a handful of rejections in the log. Keys and reasons are folded once there are too many
distinct ones (:data:`MAX_KEYS`, :data:`MAX_REASONS`), so a sender that varies them cannot grow the counts
without bound. The evaluator logs each rejection on the MCAP topic ``/rejected`` (:class:`RejectionTally`
refuses what a well-behaved service never sends: an unknown service, a count that does not grow, faster than
the rate unless the count at least doubled) and sums them, per service and reason, in the run's summary;
``twinsync report`` reads them back.

Free-form text is ours (the reason codes) or a short sanitised excerpt (:func:`excerpt`) of what arrived.
"""

from __future__ import annotations

import re
from collections import Counter

from twinsync.limits import Refusal
from twinsync.wire.messages import MAX_DETAIL, MAX_KEY, MAX_REASON, Rejection

FIRST = 3  # rejections of each (key, reason) published one by one
EVERY_S = 1.0  # s: then at most one a second, with the count so far
FINAL = "the final count"  # the detail of a service's last report of a (key, reason) at the run's end (k None)
MAX_KEYS = 64  # distinct keys counted per service; further ones are counted under OTHER_KEY
MAX_REASONS = 32  # distinct reasons counted per key; further ones as "other"
OTHER_KEY = "(other keys)"
SERVICES = ("plant", "proxy", "twin")  # the services whose rejections the evaluator takes from the wire
WORKER_PREFIX = "twin-"  # ... and a sharded fleet's twin processes' (``twin-t0``: each its own counts)
MAX_TRIPLES = len(SERVICES) * (MAX_KEYS + 1) * (MAX_REASONS + 1)

_NUMBER = re.compile(r"-?\d[\d.e+-]*")
_UNPRINTABLE = re.compile(r"[^\x20-\x7e]")
_CODE = re.compile(r"[a-z][a-z0-9-]{0,40}")


def excerpt(text: object, limit: int = MAX_DETAIL) -> str:
    """``text`` as one line of printable ASCII (anything else as '?'), cut to ``limit`` characters."""
    s = _UNPRINTABLE.sub("?", str(text))
    return s if len(s) <= limit else s[: limit - 3] + "..."


def reason_of(why: str) -> str:
    """The reason code of a refusal: its own code (a :class:`~twinsync.limits.Refusal`), else its text with the
    numbers as '#', sanitised and cut (the text is ours, but may quote what arrived)."""
    code = getattr(why, "code", None)
    if isinstance(code, str) and _CODE.fullmatch(code):
        return code
    return excerpt(_NUMBER.sub("#", why), MAX_REASON)


class RejectionLimiter:
    """One service's refusals, counted exactly by (key, reason), and which of them to publish."""

    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()
        self._reasons: dict[str, set[str]] = {}
        self._last: dict[tuple[str, str], float] = {}
        self._reported: dict[tuple[str, str], int] = {}  # the count last published of each

    def count(self, key: str, reason: str, now: float, times: int = 1) -> tuple[str, str, int, bool]:
        """Count one refusal (``times`` alike) at ``now`` (monotonic s): (key, reason) as counted (folded if there are
        too many), the count so far, and whether to publish it now (one of the first :data:`FIRST`, or the rate
        allows)."""
        key = excerpt(key, MAX_KEY)
        if key not in self._reasons and len(self._reasons) >= MAX_KEYS:
            key = OTHER_KEY
        reasons = self._reasons.setdefault(key, set())
        if reason not in reasons:
            if len(reasons) >= MAX_REASONS:
                reason = "other"
            reasons.add(reason)
        pair = (key, reason)
        self.counts[pair] += times
        n = self.counts[pair]
        if n - times < FIRST or now - self._last.get(pair, -EVERY_S) >= EVERY_S:
            self._last[pair] = now
            self._reported[pair] = n
            return key, reason, n, True
        return key, reason, n, False

    def unreported(self) -> list[tuple[str, str, int]]:
        """(key, reason, count) of each count above the one last published (the rate held it back), now taken as
        published: a service's final counts."""
        out = [(key, reason, n) for (key, reason), n in self.counts.items() if n > self._reported.get((key, reason), 0)]
        for key, reason, n in out:
            self._reported[(key, reason)] = n
        return out

    def by_reason(self) -> dict[str, int]:
        """The counts summed over keys, by reason."""
        out: Counter[str] = Counter()
        for (_, reason), n in self.counts.items():
            out[reason] += n
        return dict(out)


class RejectionTally:
    """The evaluator's record of the rejections logged: the latest count of each (service, key, reason).
    ``workers``: a sharded fleet's, whose twin processes report each as its own service, ``twin-<worker>``."""

    def __init__(self, workers: bool = False) -> None:
        self.latest: dict[tuple[str, str, str], int] = {}
        self._when: dict[tuple[str, str, str], float] = {}
        self.workers = workers

    def problem(self, msg: Rejection, now: float) -> Refusal | None:
        """Why a rejection from the wire is not one a service of this run sends (None: log it)."""
        if msg.service not in SERVICES and not (self.workers and msg.service.startswith(WORKER_PREFIX)):
            return Refusal("bad-rejection", f"a rejection from {excerpt(msg.service, 32)!r}, not a service of "
                                            f"the run's ({', '.join(SERVICES)})")
        triple = (msg.service, msg.key, msg.reason)
        last = self.latest.get(triple)
        if msg.count < 1:
            return Refusal("bad-rejection", f"a rejection count {msg.count}")
        if last is None:
            if len(self.latest) >= MAX_TRIPLES:
                return Refusal("bad-rejection", "too many distinct rejections")
        elif msg.count <= last:
            return Refusal("bad-rejection", f"a rejection count {msg.count} not above the last ({last})")
        elif (msg.count > FIRST and msg.count < 2 * last and now - self._when[triple] < EVERY_S / 2
              and not (msg.detail == FINAL and msg.k is None)):  # (a final count comes when the run ends)
            # faster than a service sends them (a backlog may bunch a service's own: a doubled count passes)
            return Refusal("bad-rejection", "rejections faster than a service sends them")
        return None

    def add(self, msg: Rejection, now: float) -> None:
        """A rejection logged (a service's from the wire, or the evaluator's own)."""
        triple = (msg.service, msg.key, msg.reason)
        self.latest[triple] = max(msg.count, self.latest.get(triple, 0))
        self._when[triple] = now

    def summary(self) -> dict:
        """``{"total": N, "by_service": {service: {reason: count}}}`` (counts summed over keys)."""
        return summarize(self.latest)


def summarize(latest: dict[tuple[str, str, str], int]) -> dict:
    """The summary of the latest count per (service, key, reason): total, and per service and reason."""
    by: dict[str, Counter[str]] = {}
    for (service, _, reason), n in latest.items():
        by.setdefault(service, Counter())[reason] += n
    return {"total": sum(latest.values()),
            "by_service": {s: dict(sorted(c.items())) for s, c in sorted(by.items())}}


def key_problem(msg: Rejection, key: str, key_service: str) -> Refusal | None:
    """Why a rejection on ``key`` (``<prefix>/rejected/<key_service>``) is not its key's service's (None: it is)."""
    if msg.service == key_service:
        return None
    return Refusal("bad-rejection", f"a rejection by {excerpt(msg.service, 32)!r} on {key}")


def counted_only(_msg: Rejection) -> None:
    """An evaluator's rejection once its log is finished (a Shell's ``on_rejection``): counted by the shell, logged
    nowhere."""


def refused_phrase(summary: dict) -> str:
    """A summary (:func:`summarize`) for people: ``5 messages refused (proxy 3, twin 2``, the caller closing it."""
    per = ", ".join(f"{svc} {sum(c.values())}" for svc, c in summary["by_service"].items())
    return f"{summary['total']} messages refused ({per}"


def from_log(objs) -> dict:
    """The summary of a log's ``/rejected`` messages (JSON objects), as :meth:`RejectionTally.summary`."""
    latest: dict[tuple[str, str, str], int] = {}
    for o in objs:
        try:
            triple, n = (str(o["service"]), str(o["key"]), str(o["reason"])), int(o["count"])
        except (KeyError, TypeError, ValueError):
            continue
        latest[triple] = max(n, latest.get(triple, 0))
    return summarize(latest)


__all__ = ["EVERY_S", "FINAL", "FIRST", "MAX_KEYS", "MAX_REASONS", "MAX_TRIPLES", "OTHER_KEY", "RejectionLimiter",
           "RejectionTally", "SERVICES", "WORKER_PREFIX", "counted_only", "excerpt", "from_log", "key_problem",
           "reason_of", "refused_phrase", "summarize"]
