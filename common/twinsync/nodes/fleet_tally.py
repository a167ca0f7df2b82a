"""The fleet evaluator's core: a fleet's ground truth and twin outputs per tick, column-wise (arrays of shape
(n, N)), the progress of every stream, completion, lateness per process, and the per-plant and fleet-wide scores.
Transport-free and log-free (the shell logs; this returns the error sample to log).

Memory: the columns the scores need (r, y, u, y' as float64; off-beam, alarm as bool: 34 bytes per plant and
sample, ~410 MB for 200 plants over 10 min at 100 Hz) go to files as they come (:class:`Columns`, written with
``pwrite``: the page cache holds them, not the process), and are read back a block of plants at a time to score at
the end (:data:`SCORE_BLOCK_BYTES`: one pass over the files per block, not per plant); in memory only the ticks
waiting for their other half (truth or twin output: a few) and the lateness records (:class:`~twinsync.nodes.clock.
Lateness`, bounded). So the evaluator's RSS stays flat while the run lasts.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from twinsync.nodes.clock import TICK_PHASE, Lateness
from twinsync.scoring.metrics import SYNC_BAND
from twinsync.scoring.result import PlantResult, Spread, fleet_spread
from twinsync.wire.fleet import FleetCloud, FleetError, FleetLink, FleetTruth, FleetTwin, FleetUplink
from twinsync.wire.run_start import MAX_SAMPLES

MAX_ABS_M = 1e6  # m: beyond this is not a ball on a beam (as the single evaluator)
SCORE_BLOCK_BYTES = 32 * 2**20  # bytes of columns read back at once to score (a block of plants, every tick)
PROCESSES = ("plant", "proxy", "twin")


def _absurd(col) -> bool:
    """A column (floats, NaN-free: the wire refuses NaN) with a value beyond :data:`MAX_ABS_M` (C-speed min/max)."""
    return bool(col) and (max(col) > MAX_ABS_M or min(col) < -MAX_ABS_M)


class Columns:
    """Per-tick rows of (N,) columns in files (one per column, row k at offset k * N * itemsize), in ``folder``
    (default: a fresh temporary one, removed by :meth:`close`); :meth:`block` reads a block of plants' values back."""

    SPEC = {"r": np.float64, "y": np.float64, "u": np.float64, "off": np.bool_, "y_twin": np.float64,
            "alarm": np.bool_}

    def __init__(self, n: int, N: int, folder: str | None = None) -> None:
        self.n, self.N = n, N
        self._tmp = tempfile.TemporaryDirectory(prefix="twinsync-fleet-cols-", dir=folder)
        self._fd = {name: os.open(os.path.join(self._tmp.name, name), os.O_RDWR | os.O_CREAT, 0o600)
                    for name in self.SPEC}
        for name, dt in self.SPEC.items():
            os.ftruncate(self._fd[name], n * N * np.dtype(dt).itemsize)

    def write(self, name: str, k: int, row) -> None:
        dt = self.SPEC[name]
        a = np.asarray(row, dtype=dt)
        os.pwrite(self._fd[name], a.tobytes(), k * self.N * a.itemsize)

    def block(self, ks: np.ndarray, i0: int, i1: int) -> dict[str, np.ndarray]:
        """Plants i0..i1-1's values at the ticks ``ks``, per column an array of shape (i1 - i0, len(ks)) whose rows
        are contiguous: one pass over the files per block of plants, not one per plant and column."""
        out = {}
        for name, dt in self.SPEC.items():
            m = np.memmap(os.path.join(self._tmp.name, name), dtype=dt, mode="r", shape=(self.n, self.N))
            out[name] = np.ascontiguousarray(m[ks, i0:i1].T)
            del m
        return out

    def close(self) -> None:
        for fd in self._fd.values():
            os.close(fd)
        self._fd = {}
        self._tmp.cleanup()


class FleetTally:
    """Aligned per-tick data of a fleet of ``n_plants`` and the progress of its streams (times: monotonic s)."""

    def __init__(self, n_plants: int, Ts: float, clock: str, now: float | None = None,
                 folder: str | None = None) -> None:
        self.N, self.Ts, self.clock = n_plants, Ts, clock
        self.cloud_frames = 1  # lockstep cloud frames per tick (a sharded fleet: one per bucket with plants)
        self._folder = folder  # where the columns' files go (default: the temporary directory)
        self.cols: Columns | None = None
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
        self.cols = Columns(n, N, self._folder)
        self._truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # k -> (r, y) waiting for its twin output
        self._twin: dict[int, np.ndarray] = {}  # k -> y' waiting for its truth
        self.have_truth, self.have_twin = np.zeros(n, bool), np.zeros(n, bool)
        self._seen = {s: np.zeros(n, bool) for s in ("uplink", "link")}
        self._cloud_seen = np.zeros(n, np.int32)  # lockstep: cloud frames taken per tick (at most cloud_frames)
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
        if isinstance(msg, FleetCloud):
            if (k is None) != (self.clock == "realtime"):
                return f"a {self.clock} cloud frame with tick {k}"
            if k is not None and self._cloud_seen[k] >= self.cloud_frames:
                return f"duplicate cloud frame for tick {k}"
            if msg.plant and (_absurd(msg.u) or _absurd(msg.y)):
                return "absurd sample in a cloud frame"
            return None
        if isinstance(msg, FleetUplink) and (_absurd(msg.u) or _absurd(msg.y)):
            return "absurd sample in an uplink tick"
        if isinstance(msg, FleetTruth) and (_absurd(msg.r) or _absurd(msg.y)):
            return "absurd position in a truth tick"
        if isinstance(msg, FleetTwin) and _absurd(msg.y):
            return "absurd twin output in a twin tick"
        return None

    def record(self, msg, now: float, arrival_ns: int) -> FleetError | None:
        """Take one checked message; the error sample of its tick once both truth and twin output are in."""
        self.last_progress = now
        lat = self.lateness
        if isinstance(msg, FleetTruth):
            k = msg.k
            c = self.cols
            r, y = np.array(msg.r), np.array(msg.y)
            c.write("r", k, r)
            c.write("y", k, y)
            c.write("u", k, msg.u)
            c.write("off", k, msg.off_beam)
            self.have_truth[k] = True
            self.ticks["truth"] += 1
            if (yt := self._twin.pop(k, None)) is not None:
                return self._error(k, r, y, yt)
            self._truth[k] = (r, y)
            return None
        if isinstance(msg, FleetTwin):
            k = msg.k
            yt = np.array(msg.y)
            self.cols.write("y_twin", k, yt)
            self.cols.write("alarm", k, msg.alarm)
            self.have_twin[k] = True
            self.arch = msg.arch
            self.ticks["twin"] += 1
            if lat:
                lat["twin"].record(msg.sent_ns - (self.t0_ns + round((k + TICK_PHASE) * lat["twin"].period_ns)))
            if (ry := self._truth.pop(k, None)) is not None:
                return self._error(k, *ry, yt)
            self._twin[k] = yt
            return None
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
            if msg.tick is not None:
                self._cloud_seen[msg.tick] += 1
            self.ticks["cloud"] += 1
            self.delivered += len(msg.plant)
            if lat and msg.tick is None:
                if msg.plant:  # one record per frame: the proxy's release of that moment
                    lat["proxy"].record(arrival_ns - min(msg.arrival_ns))
        return None

    def _error(self, k: int, r: np.ndarray, y: np.ndarray, y_twin: np.ndarray) -> FleetError:
        return FleetError(k, k * self.Ts, (r - y_twin).tolist(), (y - y_twin).tolist(),
                          (SYNC_BAND * np.abs(r)).tolist())

    def end(self, now: float) -> None:
        self.ended_at = now

    def complete(self, twin: bool = True) -> bool:
        """Every stream in (``twin`` False: but the twin output, a sharded run's, whose gaps its caller knows)."""
        n = self.n
        if n is None or self.ended_at is None:
            return False
        t = self.ticks
        cloud = t["cloud"] >= n * self.cloud_frames if self.clock == "lockstep" else self.delivered >= self.not_lost
        return (t["truth"] >= n and (t["twin"] >= n or not twin) and t["uplink"] >= n and t["link"] >= n
                and cloud)

    def stalled(self, now: float, timeout_s: float) -> bool:
        if self.ended_at is not None:
            return now - self.last_progress > timeout_s
        return self.n is not None and now - self.last_progress > 6 * timeout_s

    def samples(self) -> dict[str, int]:
        """Samples (plant x tick) taken in per stream, and those expected."""
        return {**{s: c * self.N for s, c in self.ticks.items() if s != "cloud"},
                "cloud_packets": self.delivered, "expected": (self.n or 0) * self.N}

    def scores(self, cfgs, model) -> tuple[dict[str, PlantResult], dict[str, Spread | None]]:
        """Per plant (by id) its metrics as ``twinsync experiment`` scores them
        (:func:`twinsync.scoring.metrics.score`
        over the ticks with both truth and twin output), and the fleet-wide summary (each numeric metric's mean,
        min, max over the plants)."""
        from twinsync.plant.faults import first_fault_s
        from twinsync.scoring.metrics import score

        ks = np.flatnonzero(self.have_truth & self.have_twin)
        t = ks * self.Ts  # k * Ts, as the plant computes it (one IEEE product)
        per = {}
        per_plant = max(1, len(ks)) * sum(np.dtype(d).itemsize for d in Columns.SPEC.values())
        size = max(1, SCORE_BLOCK_BYTES // per_plant)
        block, i0 = {}, 0
        for i, cfg in enumerate(cfgs):
            if i == 0 or i >= i0 + size:
                i0 = i
                block = self.cols.block(ks, i0, min(len(cfgs), i0 + size))
            col = lambda name, b=block, j=i - i0: b[name][j]  # noqa: E731 (plant i's column, read back)
            m = score(t, col("r"), col("y"), col("y_twin"), first_fault_s(cfg), col("alarm"))
            per[cfg.plant_id] = PlantResult(
                seed=cfg.seed, samples=len(ks), packets_lost=int(self.lost[i]),
                saturation_fraction=float(np.mean(np.abs(col("u")) >= cfg.plant.theta_max)) if len(ks) else 0.0,
                samples_off_beam=int(col("off").sum()), architectures={self.arch: m})
        return per, fleet_spread(per, self.arch)

    def close(self) -> None:
        """Remove the columns' files."""
        if self.cols is not None:
            self.cols.close()
            self.cols = None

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


__all__ = ["Columns", "FleetTally", "MAX_ABS_M", "PROCESSES", "SCORE_BLOCK_BYTES"]
