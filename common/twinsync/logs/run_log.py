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
    /fault          FaultEvent    a twin's fault detector raised or cleared (at sample k)
    /net            NetChange     the uplink's profile from sample k on (the start's, and each run-time change)
    /control        Control       run start / end / done
    /rejected       Rejection     a message a service refused, by reason (the first few, then a count a second)

Metadata records: ``run_id`` (the run's id, ``{"run_id": ...}``: first in the file when the evaluator was given
it, else once the run's start brought it), ``run`` (configuration, seed, clock, architecture, source of a replay),
``model`` (the identified model's JSON), ``versions`` (Python and packages), and ``summary`` (the result JSON at the
end).
"""

from __future__ import annotations

import json
import math
import operator
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import msgspec
import numpy as np

from twinsync.config import ConfigError, RunConfig
from twinsync.logs.mcap_log import LogError, LogScan, RunLog, RunLogWriter, find_metadata
from twinsync.sysid.model import IdentifiedModel

if TYPE_CHECKING:
    from twinsync.scoring.result import LinkPeriod, RunResult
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
    FaultEvent: "/fault",
    NetChange: "/net",
    Control: "/control",
    Rejection: "/rejected",
}
TOPIC_OF_TYPE: dict[str, str] = {cls.TYPE: topic for cls, topic in TOPICS.items()}
ERROR_TOPIC = TOPICS[ErrorSample]
#: What a replay can republish from a log: the raw uplink (impaired afresh) or the recorded proxied stream.
REPLAY_STREAMS = ("uplink", "cloud")
REQUIRED_TOPICS = ("/plant/truth", "/twin")  # a run log with truth (load_run asks the run's reference_topic)
#: the topic a run's twin output is scored against, by the run's reference (twinsync.config.RunConfig.reference)
REFERENCE_TOPICS = {"truth": "/plant/truth", "measured": "/plant/uplink"}


def reference_topic(meta: RunMeta, topics, path) -> str:
    """The topic a log's twin output is scored against (:data:`REFERENCE_TOPICS`); LogError if ``topics`` (the
    log's) lack it."""
    ref = REFERENCE_TOPICS[meta.config.reference]
    if ref not in topics:
        raise LogError(f"{path} is not a complete twinsync run log: missing topics {ref}")
    return ref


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


RUN_ID_RECORD = "run_id"  # the metadata record of the run's id: {"run_id": <id>}


def open_run_log(path: str | Path, meta: RunMeta, model: IdentifiedModel, versions: dict[str, str],
                 chunk_period_s: float = 1.0, *, run_id: str | None = None, exclusive: bool = False) -> RunLogWriter:
    """A writer with the run's metadata records in place (``run_id``'s first, if known); ``exclusive``: the file
    is created, never replaced (:class:`~twinsync.errors.LogWriteError` if it exists)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    first = {RUN_ID_RECORD: {"run_id": run_id}} if run_id is not None else {}
    return RunLogWriter(str(path), chunk_period_s=chunk_period_s, exclusive=exclusive, metadata={
        **first,
        "run": meta.to_record(),
        "model": {"json": model.to_json()},
        "versions": versions,
    })


def log_run_id(path: str | Path) -> str | None:
    """The run id a log (finished or cut short) records, None if it records none (or is not a log)."""
    rec = find_metadata(path, RUN_ID_RECORD)
    return None if rec is None else rec.get("run_id")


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
    fault: np.ndarray | None  # the twin's fault detector per sample (None in logs written before it had one)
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

    def result(self) -> RunResult:
        """The same object as ``twinsync experiment --json`` for this run."""
        if self.model is None:
            raise LogError(f"{self.path}: no model metadata; cannot compute the bound")
        out = run_result(self.meta, self.model, self.arch, self.t, self.r, self.y, self.u, self.off_beam,
                         self.y_twin, self.packets_lost, complete=not self.partial, samples_expected=self.expected,
                         alarm=self.alarm, net_changes=self.net_changes, fault=self.fault)
        summary = self.log.metadata.get("summary", {}).get("json")
        if summary:
            try:
                live = json.loads(summary)
                extra = {key: live.get(key) for key in ("lateness", "counts")}
            except (ValueError, AttributeError):
                extra = {}
            for key, value in extra.items():
                if value:
                    setattr(out, key, value)
        if TOPICS[Rejection] in self.log.topics:  # what services refused (a log with none has no /rejected)
            out.rejected = self.rejected
        return out

    @property
    def rejected(self) -> dict:
        """The rejections the log holds (``/rejected``): total, and per service and reason
        (:func:`twinsync.nodes.rejections.from_log`)."""
        from twinsync.nodes.rejections import from_log

        return from_log(o for _, _, o in self.log.messages(TOPICS[Rejection])) if TOPICS[Rejection] in \
            self.log.topics else from_log(())


def run_result(meta: RunMeta, model: IdentifiedModel, arch: str, t: np.ndarray, r: np.ndarray, y: np.ndarray,
               u: np.ndarray, off_beam: np.ndarray, y_twin: np.ndarray, packets_lost: int, complete: bool = True,
               samples_expected: int | None = None, alarm: np.ndarray | None = None,
               net_changes: list[tuple[int, str]] | None = None, fault: np.ndarray | None = None) -> RunResult:
    """Result object of one distributed or replayed run from its aligned arrays (as the in-process one);
    ``alarm`` the twin's sync alarm per sample, ``fault`` its fault detector's; ``net_changes`` the link's profiles
    as (first sample, label): with a run-time change, ``link_periods`` gives the twin's error over each profile's
    span. The evaluator
    computes the same, bit for bit, one sample at a time (:class:`twinsync.scoring.streaming.RunScore`)."""
    from twinsync.plant.faults import first_fault_s
    from twinsync.plant.loop import beam_report  # only to score (keeps the services' start-up light)
    from twinsync.scoring.metrics import score  # scoring: imported when used
    from twinsync.scoring.streaming import Scored

    sat = float(np.mean(np.abs(u) >= meta.config.plant.theta_max)) if len(u) else 0.0
    scored = Scored(len(t), sat, beam_report(t, off_beam), score(t, r, y, y_twin, first_fault_s(meta.config), alarm,
                                                                    fault),
                    link_periods(t, r, y_twin, meta.config.plant.Ts, net_changes or []))
    return result_of(meta, model, arch, scored, packets_lost, complete, samples_expected)


def result_of(meta: RunMeta, model: IdentifiedModel, arch: str, scored, packets_lost: int, complete: bool = True,
              samples_expected: int | None = None, bounds_for=None) -> RunResult:
    """The result object of a run from its scored figures (a :class:`twinsync.scoring.streaming.Scored`);
    ``bounds_for``: what gives the bound (:func:`twinsync.studies.experiment.result_json`)."""
    from twinsync.studies.experiment import result_json

    out = result_json(
        config=meta.config, model=model, samples=scored.samples, saturation_fraction=scored.saturation_fraction,
        beam=scored.beam, packets_lost=packets_lost, metrics={arch: scored.metrics}, complete=complete,
        samples_expected=samples_expected, bounds_for=bounds_for,
    )
    if len(scored.link_periods) > 1:
        out.link_periods = scored.link_periods
    return out


def link_periods(t: np.ndarray, r: np.ndarray, y_twin: np.ndarray, Ts: float,
                 changes: list[tuple[int, str]]) -> list[LinkPeriod]:
    """The run split at each change of the link's profile: per span, its first sample and time, the profile's
    label, how many samples were scored in it and the twin's mean |e| and RMS against the truth (m). A later
    change for the same sample replaces an earlier one."""
    from twinsync.scoring.metrics import running_sum
    from twinsync.scoring.result import LinkPeriod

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
        es = e[sel]
        out.append(LinkPeriod(from_k=k0, from_s=k0 * Ts, network=starts[k0], samples=n,
                              mean_abs_error_true=running_sum(np.abs(es)) / n if n else None,
                              rms_error_true=math.sqrt(running_sum(es * es) / n) if n else None))
    return out


#: A sample index as load_run reads it: any int an int64 holds (the arrays' dtype).
SampleIndex = Annotated[int, msgspec.Meta(ge=-(2**63), le=2**63 - 1)]


# What load_run reads of each message (msgspec ignores the other fields); gc=False: scalars only.
class _Truth(msgspec.Struct, gc=False):
    k: SampleIndex
    t: float
    r: float
    y: float
    u: float
    off_beam: bool


class _Uplink(msgspec.Struct, gc=False):  # a run without truth: the measured y is the reference
    k: SampleIndex
    t: float
    u: float
    y: float


class _Twin(msgspec.Struct, gc=False):
    k: SampleIndex
    y: float
    arch: str
    alarm: bool = False
    fault: bool | None = None  # None: a log written before the fault detector


class _Link(msgspec.Struct, gc=False):
    lost: bool


_K = operator.attrgetter("k")
_TRUTH_COLS = operator.attrgetter("t", "r", "y", "u", "off_beam")  # bools as 0.0/1.0: exact
_UPLINK_COLS = operator.attrgetter("t", "y", "y", "u")  # as the truth's, r the measured y (off_beam: never)
_TWIN_COLS = operator.attrgetter("y", "alarm")
_OBJECT = msgspec.json.Decoder()  # /control and /net: few messages, read as JSON objects


def _last_of_each(ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the distinct values of ``ks`` sorted, the position of each one's last occurrence)."""
    uniq, first_from_end = np.unique(ks[::-1], return_index=True)
    return uniq, len(ks) - 1 - first_from_end


def load_run(path: str | Path) -> RunData:
    """Read a run log and align truth and twin output by sample index; LogError on a bad file. The log is
    streamed (a chunk at a time, each topic's messages decoded into typed structs); a sample logged twice counts
    as its last copy. A run without truth (its configuration's ``reference`` "measured") is aligned on its uplink:
    r is the measured y there, as the evaluator scored it."""
    scan = LogScan(str(path), required_topics=("/twin",))
    meta = RunMeta.from_record(scan.metadata.get("run", {}))
    ref = reference_topic(meta, scan.schemas, path)
    model = None
    if "model" in scan.metadata:
        try:
            model = IdentifiedModel.from_dict(json.loads(scan.metadata["model"]["json"]))
        except (KeyError, ValueError) as exc:
            raise LogError(f"{path}: bad model metadata ({exc})") from None
    measured = ref != "/plant/truth"
    decoders = {ref: msgspec.json.Decoder(_Uplink if measured else _Truth), "/twin": msgspec.json.Decoder(_Twin)}
    decoders.update({t: msgspec.json.Decoder(_Link) if t == "/link" else _OBJECT
                     for t in ("/link", "/control", "/net") if t in scan.schemas})
    got = scan.decoded(decoders)
    truth, twin = got[ref], got["/twin"]
    truth_k = np.fromiter(map(_K, truth), dtype=np.int64, count=len(truth))
    twin_k = np.fromiter(map(_K, twin), dtype=np.int64, count=len(twin))
    truth_ks, truth_at = _last_of_each(truth_k)
    twin_ks, twin_at = _last_of_each(twin_k)
    ks, in_truth, in_twin = np.intersect1d(truth_ks, twin_ks, assume_unique=True, return_indices=True)
    if len(ks) == 0:
        raise LogError(f"{path}: no sample has both a plant {'uplink' if measured else 'truth'} and a twin output")
    ti, wi = truth_at[in_truth], twin_at[in_twin]
    arch = twin[int(twin_at[np.searchsorted(twin_ks, twin_k[0])])].arch  # the first sample's (its last copy's)
    # columns: one tuple per message (attrgetter, in C), one float array per topic, the aligned rows picked out
    if measured:
        tcols = np.zeros((len(ti), 5))
        tcols[:, :4] = np.array(list(map(_UPLINK_COLS, truth)), dtype=float).reshape(-1, 4)[ti]
    else:
        tcols = np.array(list(map(_TRUTH_COLS, truth)), dtype=float).reshape(-1, 5)[ti]
    wcols = np.array(list(map(_TWIN_COLS, twin)), dtype=float).reshape(-1, 2)[wi]
    fault = np.array([m.fault is True for m in twin], bool)[wi] if twin[0].fault is not None else None
    lost = sum(1 for m in got.get("/link", ()) if m.lost)
    expected, ended = None, False
    for o in got.get("/control", ()):
        body = o.get("body") if isinstance(o, dict) else None
        if o.get("kind") == "start" and expected is None and isinstance(body, dict) and type(body.get("n")) is int:
            expected = body["n"]  # the run's own start: the first
        ended = ended or o.get("kind") == "end"

    return RunData(
        path=str(path), meta=meta, model=model, arch=arch, k=ks.astype(int), t=tcols[:, 0].copy(),
        r=tcols[:, 1].copy(), y=tcols[:, 2].copy(), u=tcols[:, 3].copy(), off_beam=tcols[:, 4] != 0,
        y_twin=wcols[:, 0].copy(), alarm=wcols[:, 1] != 0, fault=fault,
        net_changes=[(o["k"], o["label"]) for o in got.get("/net", ())],
        packets_lost=lost, missing=len(truth_ks) + len(twin_ks) - 2 * len(ks), log=scan.run_log(),
        expected=expected, ended=ended,
    )


def versions() -> dict[str, str]:
    """Python's and the relevant packages' versions (the run log's ``versions`` record)."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("twinsync", "numpy", "scipy", "filterpy", "control", "eclipse-zenoh", "mcap"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


__all__ = ["ERROR_TOPIC", "REFERENCE_TOPICS", "REPLAY_STREAMS", "REQUIRED_TOPICS", "RUN_ID_RECORD", "RunData",
           "RunMeta", "SampleIndex", "TOPICS", "TOPIC_OF_TYPE", "link_periods", "load_run", "log_run_id",
           "open_run_log", "reference_topic", "result_of", "run_result", "schema_for", "versions"]
