"""The layout of a twinsync run log (MCAP): which topic holds which message, the run's metadata, and
turning a log back into aligned arrays and the same result object as ``twinsync experiment --json``.

Topics (JSON messages with jsonschema schemas, one per wire message type)::

    /plant/uplink   UplinkSample  plant -> proxy: k, t, u (rad), measured y (m)
    /plant/truth    TruthSample   plant ground truth: r (m), rdot (m/s), u, y, setpoint, off_beam
    /link           LinkEvent     fate of each uplink packet on the cloud link (loss mark, delay, arrival)
    /cloud          CloudFrame    what the proxy delivered to the twin (with arrival times)
    /twin           TwinSample    twin output y'_k (m)
    /error          ErrorSample   e_k = y_k - y'_k against the true and the measured position (m)
    /control        Control       run start / end / done

Metadata records: ``run`` (configuration, seed, clock, architecture, source of a replay), ``model`` (the
identified model's JSON), ``versions`` (Python and packages), and ``summary`` (the result JSON at the end).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from common.experiment import result_json, score
from common.local_loop import beam_report
from common.mcap_log import LogError, RunLog, RunLogWriter, read_log
from common.plant import PlantConfig
from common.sysid import IdentifiedModel
from common.wire import CloudFrame, Control, LinkEvent, TruthSample, TwinSample, UplinkSample, json_schema, schema_name

TOPICS: dict[type, str] = {
    UplinkSample: "/plant/uplink",
    TruthSample: "/plant/truth",
    LinkEvent: "/link",
    CloudFrame: "/cloud",
    TwinSample: "/twin",
    Control: "/control",
}
TOPIC_OF_TYPE: dict[str, str] = {cls.TYPE: topic for cls, topic in TOPICS.items()}
ERROR_TOPIC = "/error"
ERROR_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "twinsync.ErrorSample",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "description": "sample index"},
        "t": {"type": "number", "description": "sample time, s since run start"},
        "e_true": {"type": "number", "description": "true position minus twin output, m"},
        "e_measured": {"type": "number", "description": "measured position minus twin output, m"},
        "band": {"type": "number", "description": "2 % of |true position|, m (the settling band)"},
    },
    "required": ["k", "t", "e_true", "e_measured", "band"],
}
REQUIRED_TOPICS = ("/plant/truth", "/twin")


@dataclass(frozen=True)
class RunMeta:
    """A run's configuration as stored in the ``run`` metadata record."""

    seed: int = 0
    clock: str = "lockstep"
    arch: str = "kalman"
    scenario: str = "paper"
    impairment: str = "bernoulli"
    delay_s: float = 0.040
    loss: float = 0.025
    namespace: str = "twinsync"
    plant: str = "p0"
    Ts: float = 0.01
    process_var: float = 5e-6
    measurement_var: float = 1e-3
    source: str = ""  # the log a replay was fed from ("" for a live plant)

    def to_record(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items()}

    @classmethod
    def from_record(cls, rec: dict[str, str]) -> RunMeta:
        conv = {"int": int, "float": float}  # field annotations are strings (postponed evaluation)
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in rec:
                try:
                    kw[f.name] = conv.get(str(f.type), str)(rec[f.name])
                except ValueError:
                    raise LogError(f"bad run metadata {f.name}={rec[f.name]!r}") from None
        return cls(**kw)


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
    packets_lost: int
    missing: int  # plant samples without a twin output (or the reverse)
    log: RunLog

    def result(self) -> dict:
        """The same object as ``twinsync experiment --json`` for this run."""
        if self.model is None:
            raise LogError(f"{self.path}: no model metadata; cannot compute the bound")
        return run_result(self.meta, self.model, self.arch, self.t, self.r, self.y, self.u, self.off_beam,
                          self.y_twin, self.packets_lost)


def run_result(meta: RunMeta, model: IdentifiedModel, arch: str, t: np.ndarray, r: np.ndarray, y: np.ndarray,
               u: np.ndarray, off_beam: np.ndarray, y_twin: np.ndarray, packets_lost: int) -> dict:
    """Result object of one distributed or replayed run from its aligned arrays (as the in-process one)."""
    plant = PlantConfig(Ts=meta.Ts, process_var=meta.process_var, measurement_var=meta.measurement_var)
    sat = float(np.mean(np.abs(u) >= plant.params.theta_max)) if len(u) else 0.0
    return result_json(
        model=model, plant=plant, scenario=meta.scenario, seed=meta.seed, delay_s=meta.delay_s, loss=meta.loss,
        samples=len(t), saturation_fraction=sat, beam=beam_report(t, off_beam), packets_lost=packets_lost,
        metrics={arch: score(t, r, y, y_twin)},
    )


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

    def col(src: dict, key: str, dtype=float) -> np.ndarray:
        return np.array([src[k][key] for k in ks], dtype=dtype)

    return RunData(
        path=str(path), meta=meta, model=model, arch=arch, k=ks, t=col(truth, "t"), r=col(truth, "r"),
        y=col(truth, "y"), u=col(truth, "u"), off_beam=col(truth, "off_beam", bool), y_twin=col(twin, "y"),
        packets_lost=lost, missing=len(truth.keys() ^ twin.keys()), log=log,
    )
