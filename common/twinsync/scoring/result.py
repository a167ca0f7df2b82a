"""The typed result schema: what scoring a run yields, one struct per level.

* :class:`TwinMetrics` -- one architecture's metrics on one run (:func:`twinsync.scoring.metrics.score`, the
  streaming :class:`twinsync.scoring.streaming.TwinScore`, a fleet plant's).
* :class:`RunResult` -- one run: the configuration's headline, the bound, the plant's figures and each architecture's
  metrics (``twinsync experiment --json``, ``twinsync report``, the evaluator's summary).
* :class:`MeanTwinMetrics`, :class:`SeedsResult` -- the mean over seeds (``twinsync experiment --seeds N``).
* :class:`PlantResult`, :class:`FleetSummary`, :class:`FleetResult` -- a fleet run: per plant and fleet-wide
  (``twinsync up --fleet``).

The JSON of every command is the builtins of these structs (:func:`to_json`), fields in the order given here; a
field that a run does not have (no fault: no re-sync time) is left out, not null. Metric definitions: docs/science.md.
For code written against the JSON form, every struct also reads and writes like a mapping of its fields
(``m["rms_error_true"]``, ``"x" in m``, ``m.get``, ``m.keys()``: the set ones; ``m["log"] = ...``: a field only).
"""

from __future__ import annotations

from typing import Any

import msgspec
from msgspec import UNSET, UnsetType


class Record(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """A result struct that also reads like the mapping of its JSON form (set fields only, in field order) and
    takes a field by name; no other key."""

    def keys(self) -> list[str]:
        return [f for f in self.__struct_fields__ if getattr(self, f) is not UNSET]

    def items(self) -> list[tuple[str, Any]]:
        return [(f, getattr(self, f)) for f in self.keys()]

    def __getitem__(self, key: str) -> Any:
        if key not in self.__struct_fields__ or (value := getattr(self, key)) is UNSET:
            raise KeyError(key)
        return value

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self.__struct_fields__ and getattr(self, key) is not UNSET

    def get(self, key: str, default: Any = None) -> Any:
        return self[key] if key in self else default

    def __setitem__(self, key: str, value: Any) -> None:
        if key not in self.__struct_fields__:
            raise KeyError(f"{type(self).__name__} has no field {key!r}")
        setattr(self, key, value)

    def update(self, fields: dict[str, Any]) -> None:
        for key, value in fields.items():
            self[key] = value


class TwinMetrics(Record, kw_only=True):
    """One twin's metrics on one run; e = r - y' against the true position r, or y - y' against the measured y
    (m); times in s from the run's start; a settling time None: never settled (by the rule of
    :mod:`twinsync.scoring.metrics`)."""

    mean_abs_error_true: float  # m
    mean_abs_error_measured: float  # m
    rms_error_true: float  # m
    rms_error_measured: float  # m
    max_abs_error_after_25s_true: float | None  # m, max |e| at t >= 25 s (None: no sample that late)
    settling_time_s: float | None  # s, the paper's rule on |e| against the truth
    settling_time_robust_s: float | None  # s, the same rule on e's 1 s moving RMS
    settling_time_measured_s: float | None  # s, the paper's rule against the measurement
    settling_time_robust_measured_s: float | None  # s
    resync_time_s: float | None | UnsetType = UNSET  # s after the first fault until in sync for good (with a fault)
    alarms_raised: int | UnsetType = UNSET  # rising edges of the twin's sync alarm (with an alarm)
    false_alarms: int | UnsetType = UNSET  # edges raised while in sync over the whole window before
    in_sync_hours: float | UnsetType = UNSET  # h during which an edge would have been false
    false_alarms_per_hour: float | None | UnsetType = UNSET  # 1/h (None: no time in sync)
    alarm_latency_s: float | None | UnsetType = UNSET  # s from the fault to the first edge (0: already up; None: none)
    lost_sync_s: float | None | UnsetType = UNSET  # s from the fault until the twin first left sync (None: never)
    missed_alarm: bool | UnsetType = UNSET  # lost sync after the fault and no alarm
    detections: int | UnsetType = UNSET  # rising edges of the twin's fault detector (twinsync.monitor.fault)
    false_detections: int | UnsetType = UNSET  # edges before the plant's fault (all, without a fault)
    fault_free_hours: float | UnsetType = UNSET  # h before the fault (the whole run without one)
    false_detections_per_hour: float | None | UnsetType = UNSET  # 1/h
    detection_latency_s: float | None | UnsetType = UNSET  # s from the fault to the first edge (None: missed)
    missed_detection: bool | UnsetType = UNSET  # a fault and no detection after it
    # m, mean |e| vs the true position at t >= the settling window (scoring.metrics.SETTLE_WINDOW_S; None: no sample
    # that late)
    mean_abs_error_true_steady: float | None | UnsetType = UNSET


#: Times that a run may not have (None: never settled, re-synced, alarmed, lost sync): over seeds their mean is
#: over the runs that had one, beside how many did (the field named here).
COUNTED: dict[str, str] = {
    "settling_time_s": "settled_runs", "settling_time_robust_s": "settled_runs_robust",
    "settling_time_measured_s": "settled_runs_measured",
    "settling_time_robust_measured_s": "settled_runs_robust_measured",
    "resync_time_s": "resynced_runs", "alarm_latency_s": "alarmed_runs", "lost_sync_s": "lost_sync_runs",
    "detection_latency_s": "detected_runs",
}


class MeanTwinMetrics(Record, kw_only=True):
    """:class:`TwinMetrics` over seeds: each the mean (a time: over the seeds that had one, beside how many did;
    false alarms per hour pooled: all false alarms over all hours in sync)."""

    mean_abs_error_true: float
    mean_abs_error_measured: float
    rms_error_true: float
    rms_error_measured: float
    max_abs_error_after_25s_true: float | None
    settling_time_s: float | None
    settled_runs: int
    settling_time_robust_s: float | None
    settled_runs_robust: int
    settling_time_measured_s: float | None
    settled_runs_measured: int
    settling_time_robust_measured_s: float | None
    settled_runs_robust_measured: int
    resync_time_s: float | None | UnsetType = UNSET
    resynced_runs: int | UnsetType = UNSET
    alarms_raised: float | UnsetType = UNSET
    false_alarms: float | UnsetType = UNSET
    in_sync_hours: float | UnsetType = UNSET
    false_alarms_per_hour: float | None | UnsetType = UNSET
    alarm_latency_s: float | None | UnsetType = UNSET
    alarmed_runs: int | UnsetType = UNSET
    lost_sync_s: float | None | UnsetType = UNSET
    lost_sync_runs: int | UnsetType = UNSET
    missed_alarm: float | UnsetType = UNSET  # the share of seeds with a missed alarm
    detections: float | UnsetType = UNSET
    false_detections: float | UnsetType = UNSET
    fault_free_hours: float | UnsetType = UNSET
    false_detections_per_hour: float | None | UnsetType = UNSET  # pooled over the seeds
    detection_latency_s: float | None | UnsetType = UNSET
    detected_runs: int | UnsetType = UNSET
    missed_detection: float | UnsetType = UNSET  # the share of seeds with a missed detection
    mean_abs_error_true_steady: float | None | UnsetType = UNSET  # m, the mean over the seeds that have one


class BoundRatio(Record, kw_only=True):
    """The headline: the best twin's mean |e| (m) against the loss-aware bound (c)."""

    best: str  # the architecture
    mean_abs: float  # m
    ratio: float
    ratio_sd: float | None | UnsetType = UNSET  # how much one run's ratio scatters (a twin at the bound)


class Headline(Record, kw_only=True):
    """The headline that cannot flatter (:func:`twinsync.scoring.headline.headline`): one architecture chosen for
    every seed alike -- the one with the lowest mean steady ratio -- its steady mean |e| (after the settling window)
    against the steady loss-aware bound (c), with a 95 % t-interval over the seeds, and its whole-run ratio."""

    best_fixed_arch: str
    ratio_steady: float  # mean over seeds of mean_abs_error_true_steady / bound with_loss_mean_abs
    ratio_steady_ci95: tuple[float, float] | None  # the 95 % t-interval of that mean over the seeds (None: one run)
    ratio_run: float  # mean over seeds of its mean_abs_error_true / (c) over the run (Bounds.headline)
    settle_window_s: float  # s, the samples before it are left out of the steady figures
    seeds: int  # n, the runs the ratios are over
    mean_abs_steady: float  # m, its steady mean |e| (mean over seeds)
    bound_steady: float  # m, the steady bound (c) (mean over seeds)
    ratio_steady_by_arch: dict[str, float]  # every architecture's mean steady ratio, in the runs' order


class LinkPeriod(Record, kw_only=True):
    """The twin's error over one span of the run during which the link kept one profile."""

    from_k: int  # the span's first sample
    from_s: float  # s
    network: str  # the profile's label
    samples: int
    mean_abs_error_true: float | None  # m (None: no sample scored in the span)
    rms_error_true: float | None  # m


class RunResult(Record, kw_only=True):
    """One scored run (``twinsync experiment --json``; ``twinsync report`` and the evaluator give the same from a
    run's log, with what only a distributed run has: counts, rejections, lateness, outages)."""

    path: str | UnsetType = UNSET  # the log (report of several logs)
    seed: int
    scenario: str
    delay_s: float  # s, the link's mean delay
    loss: float  # the link's loss rate
    network: str  # the link's label
    samples: int  # scored
    samples_expected: int
    complete: bool
    acceleration_gain: float  # m/s^2/rad, the identified model's
    true_acceleration_gain: float  # m/s^2/rad, the plant's linearisation
    bound: dict[str, Any]  # :meth:`twinsync.scoring.bound.Bounds.as_dict` (m, s), and how it sees a netem link
    plant: dict[str, Any]  # saturation_fraction, samples_off_beam, first_off_beam_s (s)
    packets_lost: int
    architectures: dict[str, TwinMetrics]
    #: "measured": scored against the measured y (the plant had no truth: a PLC's u and y alone); the "true"
    #: figures are then against y, and there is no bound (nor bound ratio, nor headline). Unset: the truth
    reference: str | UnsetType = UNSET
    bound_ratio: BoundRatio | UnsetType = UNSET
    headline: Headline | UnsetType = UNSET  # the run's own figures (ci95 None); left out without a steady figure
    link_periods: list[LinkPeriod] | UnsetType = UNSET  # with a run-time change of the link
    lateness: dict[str, Any] | UnsetType = UNSET  # real time: each service's late ticks
    counts: dict[str, Any] | UnsetType = UNSET  # what the evaluator took in, per stream
    rejected: dict[str, Any] | UnsetType = UNSET  # what the services refused, per service and reason
    packets_unfated: int | UnsetType = UNSET  # of packets_lost: no proxy drew their fate (it was down)
    twin_gaps: list[dict[str, Any]] | UnsetType = UNSET  # where the twin's output has a gap, and its re-sync
    outages: list[dict[str, Any]] | UnsetType = UNSET  # sample windows no proxy fated, and the re-sync after
    twin_stale: dict[str, Any] | UnsetType = UNSET  # twin outputs that came too late to be scored
    segments: list[Any] | UnsetType = UNSET  # the log's segments (an evaluator restarted)
    log: str | UnsetType = UNSET  # the run's MCAP log
    plots: list[str] | UnsetType = UNSET  # the figures written


class MeanOfSeeds(Record, kw_only=True):
    """The means over seeds of :class:`RunResult`'s figures."""

    architectures: dict[str, MeanTwinMetrics]
    acceleration_gain: float
    true_acceleration_gain: float
    bound: dict[str, Any]
    bound_ratio: BoundRatio  # best: the architecture best in most seeds


class SeedsResult(Record, kw_only=True):
    """``twinsync experiment --seeds N`` (N > 1): every seed's run and their means."""

    seeds: list[int]
    mean: MeanOfSeeds
    headline: Headline | UnsetType = UNSET  # over the seeds; left out without a steady figure
    runs: list[RunResult]
    plots: list[str] | UnsetType = UNSET


class PlantResult(Record, kw_only=True):
    """One plant of a fleet run."""

    seed: int
    samples: int
    packets_lost: int
    saturation_fraction: float
    samples_off_beam: int
    architectures: dict[str, TwinMetrics]
    bucket: int | UnsetType = UNSET  # sharded: the plant's bucket
    served: list[Any] | UnsetType = UNSET  # sharded: which twin process served which ticks
    twin_gaps: list[Any] | UnsetType = UNSET  # sharded: ticks no twin process served


class Spread(Record, kw_only=True):
    """One metric over a fleet's plants."""

    mean: float
    min: float
    max: float
    plants: int  # the plants that have the metric


def _numpy_scalar(obj: Any) -> Any:
    """A numpy scalar as the Python number it holds (``json`` writes a numpy float as its float)."""
    item = getattr(obj, "item", None)
    if item is None or getattr(obj, "shape", None) != ():
        raise TypeError(f"cannot encode a {type(obj).__name__} in a result")
    return item()


class FleetSummary(Record, kw_only=True):
    """A fleet run as a whole."""

    plants: int
    arch: str
    clock: str
    complete: bool
    samples: dict[str, int]  # taken in per stream (plant x tick), and expected
    packets_lost: int
    metrics: dict[str, Spread | None]  # each metric over the plants (:func:`fleet_spread`)
    bad_messages: int


class FleetResult(Record, kw_only=True):
    """A fleet run (``twinsync up --fleet N --json``, the fleet log's summary, ``twinsync report`` of it)."""

    fleet: FleetSummary
    plants: dict[str, Any]  # per plant id: a :class:`PlantResult` (a dict of its shard record if not scored)
    log: str
    lateness: dict[str, Any] | UnsetType = UNSET  # real time: each process's late ticks
    shard: dict[str, Any] | UnsetType = UNSET  # sharded: who served which buckets
    rejected: dict[str, Any] | UnsetType = UNSET  # every service's refusals: total, by service (or worker), reason


def to_json(result: Any) -> Any:
    """The JSON form (builtins: dicts in field order, lists, numbers, strings) of a result struct, or of anything
    holding them; for ``json.dumps``."""
    return msgspec.to_builtins(result, enc_hook=_numpy_scalar)


def fleet_spread(per: dict[str, PlantResult], arch: str) -> dict[str, Spread | None]:
    """Each numeric metric of ``arch``'s twins over the plants: mean, min, max and how many have it (None: none)."""
    import numpy as np

    rows = [p.architectures[arch] for p in per.values()]
    out: dict[str, Spread | None] = {}
    for name in rows[0].keys() if rows else ():
        nums = [v for v in (row.get(name) for row in rows)
                if isinstance(v, int | float) and not isinstance(v, bool) and v == v]
        out[name] = Spread(mean=float(np.mean(nums)), min=float(min(nums)), max=float(max(nums)),
                           plants=len(nums)) if nums else None
    return out


__all__ = ["COUNTED", "BoundRatio", "FleetResult", "FleetSummary", "Headline", "LinkPeriod", "MeanOfSeeds",
           "MeanTwinMetrics", "PlantResult", "Record", "RunResult", "SeedsResult", "Spread", "TwinMetrics",
           "fleet_spread", "to_json"]
