"""What a fleet's live view shows (``twinsync up --fleet N --live``): pure, transport-free.

The fleet evaluator serves every channel it logs, as the MCAP file has them (``/fleet/error`` plotted as
``/fleet/error.e_true[3]`` is plant 3), but hundreds of columns at 100 Hz are hard to read live. So the view adds
one compact topic, ``/fleet/live`` (:class:`FleetLive`), a message every :data:`LIVE_PERIOD_S` of the run's time
(every tick of a slower run): the fleet-wide mean and max of |e| = |r - y'| (m) over the plants scored at that tick,
the worst plant's id and |e|, and the error e (m) of a selected few plants by id (``--live-plants``, default the
first :data:`DEFAULT_LIVE_PLANTS`), which Foxglove plots as ``/fleet/live.selected.p3``. The worst-plant field says
where to look next; the per-plant columns of the served ``/fleet/error`` hold every other plant.
"""

from __future__ import annotations

import math

import msgspec

LIVE_TOPIC = "/fleet/live"
LIVE_PERIOD_S = 0.1  # s of the run's time between two /fleet/live messages
DEFAULT_LIVE_PLANTS = 4  # plants whose error /fleet/live carries when none are named


class FleetLive(msgspec.Struct, frozen=True, forbid_unknown_fields=True, gc=False):
    """The fleet at tick k (t = k Ts, s): |e| = |r - y'| (m) over the ``scored`` plants with both truth and twin
    output at k (mean, max, and the worst plant), and each selected plant's e (m; None: not scored at k)."""

    k: int
    t: float
    scored: int
    mean_abs_e: float | None
    max_abs_e: float | None
    worst: str | None
    selected: dict[str, float | None]


def live_schema() -> tuple[str, dict]:
    """The Foxglove schema (name, JSON Schema) of :class:`FleetLive`."""
    (schema,), defs = msgspec.json.schema_components([FleetLive], ref_template="#/$defs/{name}")
    return "twinsync.FleetLive", defs.get("FleetLive", schema)


def encode_live(msg: FleetLive) -> bytes:
    return _ENC.encode(msg)


_ENC = msgspec.json.Encoder()


def selected_plants(ids: tuple[str, ...] | list[str], text: str | None) -> tuple[str, ...]:
    """The plants ``--live-plants`` names (``"p0,p3"``), else the first :data:`DEFAULT_LIVE_PLANTS`; ValueError
    naming an id that is not the fleet's."""
    if text is None:
        return tuple(ids[:DEFAULT_LIVE_PLANTS])
    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    if not names:
        raise ValueError("--live-plants takes plant ids, comma-separated (e.g. p0,p3)")
    known = set(ids)
    if bad := [s for s in names if s not in known]:
        raise ValueError(f"--live-plants: {', '.join(bad[:3])} not in the fleet (its plants: {ids[0]}..{ids[-1]})")
    return names


class FleetLiveView:
    """Which ticks the view summarises and the summary of one: ``ids`` the fleet's plants in column order."""

    def __init__(self, ids: tuple[str, ...] | list[str], selected: tuple[str, ...], Ts: float,
                 period_s: float = LIVE_PERIOD_S) -> None:
        self.ids = tuple(ids)
        self.every = max(1, round(period_s / Ts))  # ticks
        self.selected = tuple(selected)
        self._cols = [(pid, self.ids.index(pid)) for pid in selected]

    def due(self, k: int) -> bool:
        return k % self.every == 0

    def summary(self, k: int, t: float, e_true) -> FleetLive:
        """The tick's :class:`FleetLive` from its column of e = r - y' (m; None where a plant is not scored)."""
        scored = [(abs(e), i) for i, e in enumerate(e_true) if e is not None and math.isfinite(e)]
        worst = max(scored) if scored else None
        return FleetLive(k, t, len(scored), math.fsum(a for a, _ in scored) / len(scored) if scored else None,
                         worst[0] if worst else None, self.ids[worst[1]] if worst else None,
                         {pid: e_true[i] for pid, i in self._cols})


__all__ = ["DEFAULT_LIVE_PLANTS", "FleetLive", "FleetLiveView", "LIVE_PERIOD_S", "LIVE_TOPIC", "encode_live",
           "live_schema", "selected_plants"]
