"""The layout of a twinsync run log (MCAP): which topic holds which message, the run's metadata, and
turning a log back into aligned arrays and the same result object as ``twinsync experiment --json``.

Topics (JSON messages with jsonschema schemas, one per wire message type)::

    /plant/uplink   UplinkSample  plant -> proxy: k, t, u (rad), measured y (m)
    /plant/truth    TruthSample   plant ground truth: r (m), rdot (m/s), u, y, setpoint, off_beam
    /link           LinkEvent     fate of each uplink packet on the cloud link (loss mark, delay, arrival)
    /cloud          CloudFrame    what the proxy delivered to the twin (with arrival times)
    /twin           TwinSample    twin output y'_k (m)
    /error          ErrorSample   e_k = y_k - y'_k against the true and the measured position (m)
    /alarm          AlarmEvent    a twin's sync alarm raised or cleared (at sample k, with its health figures)
    /net            NetChange     the uplink's profile from sample k on (the start's, and each run-time change)
    /control        Control       run start / end / done
    /rejected       Rejection     a message a service refused, by reason (the first few, then a count a second)

Metadata records: ``run`` (configuration, seed, clock, architecture, source of a replay), ``model`` (the
identified model's JSON), ``versions`` (Python and packages), and ``summary`` (the result JSON at the end).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twinsync.config import ConfigError, RunConfig
from twinsync.local_loop import beam_report
from twinsync.mcap_log import LogError, RunLog, RunLogWriter, read_log
from twinsync.model import IdentifiedModel
from twinsync.wire import (
    AlarmEvent,
    CloudFrame,
    Control,
    ErrorSample,
    LinkEvent,
    NetChange,
    Rejection,
    TruthSample,
    TwinSample,
    UplinkSample,
    json_schema,
    schema_name,
)

TOPICS: dict[type, str] = {
    UplinkSample: "/plant/uplink",
    TruthSample: "/plant/truth",
    LinkEvent: "/link",
    CloudFrame: "/cloud",
    TwinSample: "/twin",
    ErrorSample: "/error",
    AlarmEvent: "/alarm",
    NetChange: "/net",
    Control: "/control",
    Rejection: "/rejected",
}
TOPIC_OF_TYPE: dict[str, str] = {cls.TYPE: topic for cls, topic in TOPICS.items()}
ERROR_TOPIC = TOPICS[ErrorSample]
#: What a replay can republish from a log: the raw uplink (impaired afresh) or the recorded proxied stream.
REPLAY_STREAMS = ("uplink", "cloud")
REQUIRED_TOPICS = ("/plant/truth", "/twin")


#: The flat ``run`` record fields of logs written before the configuration travelled whole, as dotted keys.
_LEGACY_RUN_FIELDS = {"seed": ("seed", int), "delay_s": ("network.delay_s", float), "loss": ("network.loss", float),
                      "namespace": ("namespace", str), "plant": ("plant_id", str), "Ts": ("plant.Ts", float),
                      "process_var": ("noise.process_var", float), "measurement_var": ("noise.measurement_var", float),
                      "impairment": ("network.model", str)}


@dataclass(frozen=True)
class RunMeta:
    """A run as stored in the ``run`` metadata record: the whole configuration (TOML, under ``config``), the
    architecture that ran, the clock it ran on, and the log a replay was fed from. A few fields are repeated
    flat (seed, clock, architecture, scenario, delay, loss) for a human reading the file's metadata."""

    config: RunConfig = field(default_factory=RunConfig)
    arch: str = ""
    clock: str = ""  # default: the configuration's ("in-process" for a log exported from the experiment)
    source: str = ""  # the log a replay was fed from ("" for a live plant)

    def __post_init__(self) -> None:
        if not self.clock:
            object.__setattr__(self, "clock", self.config.clock)

    def to_record(self) -> dict[str, str]:
        c = self.config
        return {"config": c.to_toml(), "arch": self.arch, "clock": self.clock, "source": self.source,
                "seed": str(c.seed), "scenario": c.scenario.name, "delay_s": str(c.network.mean_delay_s),
                "loss": str(c.network.loss_rate), "network": c.network.label(), "namespace": c.namespace,
                "plant": c.plant_id}

    @classmethod
    def from_record(cls, rec: dict[str, str]) -> RunMeta:
        """The run of a log; LogError on a configuration that does not load."""
        try:
            if "config" in rec:
                config = RunConfig.from_toml(rec["config"], source="the log's run configuration")
            else:  # an older log: rebuild what it recorded, the rest takes its defaults
                over = {}
                for name, (key, conv) in _LEGACY_RUN_FIELDS.items():
                    if name in rec:
                        try:
                            over[key] = conv(rec[name])
                        except ValueError:
                            raise LogError(f"bad run metadata {name}={rec[name]!r}") from None
                config = RunConfig().with_overrides(over)
        except ConfigError as exc:
            raise LogError(f"bad run configuration in the log ({exc})") from None
        clock = rec.get("clock", "")
        return cls(config=config, arch=rec.get("arch", ""), clock=clock, source=rec.get("source", ""))


def schema_for(cls: type) -> tuple[str, dict]:
    return schema_name(cls), json_schema(cls)


def open_run_log(path: str | Path, meta: RunMeta, model: IdentifiedModel, versions: dict[str, str],
                 chunk_period_s: float = 1.0) -> RunLogWriter:
    """A writer with the run's metadata records in place."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return RunLogWriter(str(path), chunk_period_s=chunk_period_s, metadata={
        "run": meta.to_record(),
        "model": {"json": model.to_json()},
        "versions": versions,
    })


@dataclass
class RunData:
    """A run log as aligned arrays (index = position in ``k``)."""

    path: str
    meta: RunMeta
    model: IdentifiedModel | None
    arch: str
    k: np.ndarray
    t: np.ndarray
    r: np.ndarray  # true position, m
    y: np.ndarray  # measured position, m
    u: np.ndarray  # gear command, rad
    off_beam: np.ndarray
    y_twin: np.ndarray  # m
    alarm: np.ndarray  # the twin's sync alarm per sample (False in logs written before it had one)
    net_changes: list  # the link's profiles as (first sample, label), from /net (empty before it existed)
    packets_lost: int
    missing: int  # plant samples without a twin output (or the reverse)
    log: RunLog
    expected: int | None = None  # samples the run was to have (its start message), None if unknown
    ended: bool = False  # the plant's end message is in the log

    @property
    def partial(self) -> bool:
        """The log holds less than the whole run (stopped early, a service died, or cut short and recovered)."""
        return not self.ended or (self.expected is not None and len(self.k) < self.expected)

    def result(self) -> dict:
        """The same object as ``twinsync experiment --json`` for this run."""
        if self.model is None:
            raise LogError(f"{self.path}: no model metadata; cannot compute the bound")
        out = run_result(self.meta, self.model, self.arch, self.t, self.r, self.y, self.u, self.off_beam,
                         self.y_twin, self.packets_lost, complete=not self.partial, samples_expected=self.expected,
                         alarm=self.alarm, net_changes=self.net_changes)
        summary = self.log.metadata.get("summary", {}).get("json")
        if summary:
            try:
                lateness = json.loads(summary).get("lateness")
            except (ValueError, AttributeError):
                lateness = None
            if lateness:
                out["lateness"] = lateness
        if TOPICS[Rejection] in self.log.topics:  # what services refused (a log with none has no /rejected)
            out["rejected"] = self.rejected
        return out

    @property
    def rejected(self) -> dict:
        """The rejections the log holds (``/rejected``): total, and per service and reason
        (:func:`twinsync.rejections.from_log`)."""
        from twinsync.rejections import from_log

        return from_log(o for _, _, o in self.log.messages(TOPICS[Rejection])) if TOPICS[Rejection] in \
            self.log.topics else from_log(())


def run_result(meta: RunMeta, model: IdentifiedModel, arch: str, t: np.ndarray, r: np.ndarray, y: np.ndarray,
               u: np.ndarray, off_beam: np.ndarray, y_twin: np.ndarray, packets_lost: int, complete: bool = True,
               samples_expected: int | None = None, alarm: np.ndarray | None = None,
               net_changes: list[tuple[int, str]] | None = None) -> dict:
    """Result object of one distributed or replayed run from its aligned arrays (as the in-process one);
    ``alarm`` the twin's sync alarm per sample; ``net_changes`` the link's profiles as (first sample, label):
    with a run-time change, ``link_periods`` gives the twin's error over each profile's span."""
    from twinsync.experiment import first_fault_s, result_json, score  # scoring: imported when used

    sat = float(np.mean(np.abs(u) >= meta.config.plant.theta_max)) if len(u) else 0.0
    out = result_json(
        config=meta.config, model=model, samples=len(t), saturation_fraction=sat, beam=beam_report(t, off_beam),
        packets_lost=packets_lost, metrics={arch: score(t, r, y, y_twin, first_fault_s(meta.config), alarm)},
        complete=complete, samples_expected=samples_expected,
    )
    periods = link_periods(t, r, y_twin, meta.config.plant.Ts, net_changes or [])
    if len(periods) > 1:
        out["link_periods"] = periods
    return out


def link_periods(t: np.ndarray, r: np.ndarray, y_twin: np.ndarray, Ts: float,
                 changes: list[tuple[int, str]]) -> list[dict]:
    """The run split at each change of the link's profile: per span, its first sample and time, the profile's
    label, how many samples were scored in it and the twin's mean |e| and RMS against the truth (m). A later
    change for the same sample replaces an earlier one."""
    starts: dict[int, str] = {}
    for k, label in sorted(changes, key=lambda c: c[0]):
        starts[int(k)] = label
    ks = np.rint(np.asarray(t, float) / Ts).astype(int)
    e = np.asarray(r, float) - np.asarray(y_twin, float)
    bounds = sorted(starts)
    out = []
    for i, k0 in enumerate(bounds):
        k1 = bounds[i + 1] if i + 1 < len(bounds) else None
        sel = (ks >= k0) & (ks < k1) if k1 is not None else ks >= k0
        n = int(np.count_nonzero(sel))
        out.append({"from_k": k0, "from_s": k0 * Ts, "network": starts[k0], "samples": n,
                    "mean_abs_error_true": float(np.mean(np.abs(e[sel]))) if n else None,
                    "rms_error_true": float(np.sqrt(np.mean(e[sel] ** 2))) if n else None})
    return out


def load_run(path: str | Path) -> RunData:
    """Read a run log and align truth and twin output by sample index; LogError on a bad file."""
    log = read_log(str(path), required_topics=REQUIRED_TOPICS)
    meta = RunMeta.from_record(log.metadata.get("run", {}))
    model = None
    if "model" in log.metadata:
        try:
            model = IdentifiedModel.from_dict(json.loads(log.metadata["model"]["json"]))
        except (KeyError, ValueError) as exc:
            raise LogError(f"{path}: bad model metadata ({exc})") from None
    truth = {o["k"]: o for _, _, o in log.messages("/plant/truth")}
    twin = {o["k"]: o for _, _, o in log.messages("/twin")}
    ks = np.array(sorted(truth.keys() & twin.keys()), dtype=int)
    if len(ks) == 0:
        raise LogError(f"{path}: no sample has both a plant truth and a twin output")
    arch = next(iter(twin.values()))["arch"]
    lost = sum(1 for _, _, o in log.messages("/link") if o["lost"]) if "/link" in log.topics else 0
    expected, ended = None, False
    for _, _, o in log.messages("/control") if "/control" in log.topics else ():
        body = o.get("body") if isinstance(o, dict) else None
        if o.get("kind") == "start" and expected is None and isinstance(body, dict) and type(body.get("n")) is int:
            expected = body["n"]  # the run's own start: the first
        ended = ended or o.get("kind") == "end"

    def col(src: dict, key: str, dtype=float) -> np.ndarray:
        return np.array([src[k][key] for k in ks], dtype=dtype)

    return RunData(
        path=str(path), meta=meta, model=model, arch=arch, k=ks, t=col(truth, "t"), r=col(truth, "r"),
        y=col(truth, "y"), u=col(truth, "u"), off_beam=col(truth, "off_beam", bool), y_twin=col(twin, "y"),
        alarm=np.array([twin[k].get("alarm", False) is True for k in ks], dtype=bool),
        net_changes=[(o["k"], o["label"]) for _, _, o in log.messages("/net")] if "/net" in log.topics else [],
        packets_lost=lost, missing=len(truth.keys() ^ twin.keys()), log=log, expected=expected, ended=ended,
    )
