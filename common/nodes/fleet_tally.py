"""The fleet evaluator's core: a fleet's ground truth and twin outputs per tick, column-wise (arrays of shape
(n, N)), the progress of every stream, completion, lateness per process, and the per-plant and fleet-wide scores.
Transport-free and log-free (the shell logs; this returns the error sample to log).

Memory: the aligned columns the scores need (r, y, u, y' as float64; off-beam, alarm as bool) are allocated for
the whole run up front, 34 bytes per plant and sample (200 plants, 10 min at 100 Hz: ~410 MB, touched as it fills);
nothing else grows with the run but the lateness records (:class:`~twinsync.nodes.clock.Lateness`, bounded).
"""

from __future__ import annotations

import time

import numpy as np

from twinsync.fleet_wire import FleetCloud, FleetError, FleetLink, FleetTruth, FleetTwin, FleetUplink
from twinsync.metrics import SYNC_BAND
from twinsync.nodes.clock import TICK_PHASE, Lateness
from twinsync.run_start import MAX_SAMPLES

MAX_ABS_M = 1e6  # m: beyond this is not a ball on a beam (as the single evaluator)
PROCESSES = ("plant", "proxy", "twin")


class FleetTally:
    """Aligned per-tick data of a fleet of ``n_plants`` and the progress of its streams (times: monotonic s)."""

    def __init__(self, n_plants: int, Ts: float, clock: str, now: float | None = None) -> None:
        self.N, self.Ts, self.clock = n_plants, Ts, clock
        self.n: int | None = None
        self.arch = ""
        self.ended_at: float | None = None
        self.t0_ns = 0
        self.lateness: dict[str, Lateness] = {}
        self.ticks = {"uplink": 0, "truth": 0, "link": 0, "twin": 0, "cloud": 0}
        self.delivered = 0
        self.not_lost = 0
        self.lost = np.zeros(n_plants, dtype=np.int64)
        self.last_progress = time.monotonic() if now is None else now
        self._seen: dict[str, np.ndarray] = {}

    def start(self, body: dict, now: float) -> None:
        """The fleet's start message (checked by the shell): n, t0, and in real time the lateness records."""
        n = int(body["n"])
        self.n = n
        self.t0_ns = int(body["t0_ns"])
        N = self.N
        self.r, self.y, self.u, self.y_twin = (np.zeros((n, N)) for _ in range(4))
        self.off, self.alarm = np.zeros((n, N), bool), np.zeros((n, N), bool)
        self.have_truth, self.have_twin = np.zeros(n, bool), np.zeros(n, bool)
        self._seen = {s: np.zeros(n, bool) for s in ("uplink", "link")}
        if self.clock == "realtime":
            period = round(float(body.get("Ts", self.Ts)) * 1e9)
            self.lateness = {p: Lateness(period) for p in PROCESSES}
        self.last_progress = now

    def check(self, msg) -> str | None:
        """Why a well-formed message cannot be part of this fleet's run (None: it can)."""
        if self.n is None:
            return "a fleet message before the start"
        k = msg.tick if isinstance(msg, FleetCloud) else msg.k
        if k is not None and not 0 <= k < min(self.n, MAX_SAMPLES):
            return f"tick k={k} outside the run (0..{self.n - 1})"
        seen = {FleetTruth: self.have_truth, FleetTwin: self.have_twin}.get(type(msg))
        if seen is None and type(msg) in (FleetUplink, FleetLink):
            seen = self._seen["uplink" if isinstance(msg, FleetUplink) else "link"]
        if seen is not None and seen[k]:
            return f"duplicate {type(msg).__name__} for k={k}"
        if isinstance(msg, FleetTruth) and not max(map(abs, msg.r + msg.y)) <= MAX_ABS_M:
            return "absurd position in a truth tick"
        if isinstance(msg, FleetTwin) and not max(map(abs, msg.y)) <= MAX_ABS_M:
            return "absurd twin output in a twin tick"
        return None

    def record(self, msg, now: float, arrival_ns: int) -> FleetError | None:
        """Take one checked message; the error sample of its tick once both truth and twin output are in."""
        self.last_progress = now
        lat = self.lateness
        if isinstance(msg, FleetTruth):
            k = msg.k
            self.r[k], self.y[k], self.u[k], self.off[k] = msg.r, msg.y, msg.u, msg.off_beam
            self.have_truth[k] = True
            self.ticks["truth"] += 1
            return self._error(k)
        if isinstance(msg, FleetTwin):
            k = msg.k
            self.y_twin[k], self.alarm[k] = msg.y, msg.alarm
            self.have_twin[k] = True
            self.arch = msg.arch
            self.ticks["twin"] += 1
            if lat:
                lat["twin"].record(msg.sent_ns - (self.t0_ns + round((k + TICK_PHASE) * lat["twin"].period_ns)))
            return self._error(k)
        if isinstance(msg, FleetUplink):
            self._seen["uplink"][msg.k] = True
            self.ticks["uplink"] += 1
            if lat:
                lat["plant"].record(msg.sent_ns - (self.t0_ns + msg.k * lat["plant"].period_ns))
        elif isinstance(msg, FleetLink):
            self._seen["link"][msg.k] = True
            self.ticks["link"] += 1
            lost = np.array(msg.lost, bool)
            self.lost += lost
            self.not_lost += self.N - int(lost.sum())
        elif isinstance(msg, FleetCloud):
            self.ticks["cloud"] += 1
            self.delivered += len(msg.packets)
            if lat and msg.tick is None:
                late = max((arrival_ns - p.arrival_ns for p in msg.packets), default=None)
                if late is not None:  # one record per frame: the proxy's release of that moment
                    lat["proxy"].record(late)
        return None

    def _error(self, k: int) -> FleetError | None:
        if not (self.have_truth[k] and self.have_twin[k]):
            return None
        e = self.r[k] - self.y_twin[k]
        return FleetError(k, k * self.Ts, e.tolist(), (self.y[k] - self.y_twin[k]).tolist(),
                          (SYNC_BAND * np.abs(self.r[k])).tolist())

    def end(self, now: float) -> None:
        self.ended_at = now

    def complete(self) -> bool:
        n = self.n
        if n is None or self.ended_at is None:
            return False
        t = self.ticks
        cloud = t["cloud"] >= n if self.clock == "lockstep" else self.delivered >= self.not_lost
        return t["truth"] >= n and t["twin"] >= n and t["uplink"] >= n and t["link"] >= n and cloud

    def stalled(self, now: float, timeout_s: float) -> bool:
        if self.ended_at is not None:
            return now - self.last_progress > timeout_s
        return self.n is not None and now - self.last_progress > 6 * timeout_s

    def samples(self) -> dict[str, int]:
        """Samples (plant x tick) taken in per stream, and those expected."""
        return {**{s: c * self.N for s, c in self.ticks.items() if s != "cloud"},
                "cloud_packets": self.delivered, "expected": (self.n or 0) * self.N}

    def scores(self, cfgs, model) -> tuple[dict[str, dict], dict]:
        """Per plant (by id) its metrics as ``twinsync experiment`` scores them (:func:`twinsync.experiment.score`
        over the ticks with both truth and twin output), and the fleet-wide summary (each numeric metric's mean,
        min, max over the plants)."""
        from twinsync.experiment import first_fault_s, score

        ks = np.flatnonzero(self.have_truth & self.have_twin)
        t = ks * self.Ts  # k * Ts, as the plant computes it (one IEEE product)
        per = {}
        for i, cfg in enumerate(cfgs):
            m = score(t, self.r[ks, i], self.y[ks, i], self.y_twin[ks, i], first_fault_s(cfg), self.alarm[ks, i])
            per[cfg.plant_id] = {"seed": cfg.seed, "samples": len(ks), "packets_lost": int(self.lost[i]),
                                 "saturation_fraction": float(np.mean(np.abs(self.u[ks, i]) >= cfg.plant.theta_max))
                                 if len(ks) else 0.0,
                                 "samples_off_beam": int(self.off[ks, i].sum()), "architectures": {self.arch: m}}
        keys = next(iter(per.values()))["architectures"][self.arch].keys() if per else ()
        fleet = {}
        for name in keys:
            vals = [p["architectures"][self.arch][name] for p in per.values()]
            nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and v == v]
            fleet[name] = ({"mean": float(np.mean(nums)), "min": float(min(nums)), "max": float(max(nums)),
                            "plants": len(nums)} if nums else None)
        return per, fleet

    def lateness_summary(self) -> dict[str, dict] | None:
        return {p: lat.summary() for p, lat in self.lateness.items()} if self.lateness else None

    def live_line(self) -> str:
        got = int((self.have_truth & self.have_twin).sum()) if self.n is not None else 0
        late = "" if not self.lateness else " | late ticks " + " ".join(
            f"{p} {lat.late_ticks}" for p, lat in self.lateness.items())
        lost = int(self.lost.sum())
        links = self.ticks["link"] * self.N
        return (f"progress samples {got}/{self.n or 0} | fleet of {self.N} | loss seen "
                f"{lost / links if links else 0.0:.1%}{late}")
