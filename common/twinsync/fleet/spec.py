"""A fleet: N plants of one run, each with its own plant id (its key), seed and configuration.

The fleet's definition, every default written once here: :func:`fleet_of_size` derives N plants from one
:class:`~twinsync.config.RunConfig` (ids ``p0..p{N-1}``, seeds ``seed + i``); a fleet file (TOML) gives either
``n = 50`` or a list of plants, each ``{id = "a", seed = 3, set = {"network.loss" = 0.1}}`` (``set``: dotted keys of
that plant's configuration, over the run's). Checked whole before anything starts (:class:`ConfigError`, one line):
at least one plant, unique valid ids, one sample time and length for every plant (they are stepped together).

A fleet's run is keyed ``<namespace>/<FLEET_ID>/...`` (the services' control, liveliness and batch streams); each
plant keeps its own id inside the messages (one column per plant, in the fleet's order).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from twinsync import toml_input
from twinsync.config import MAX_ID, RunConfig
from twinsync.errors import ConfigError

FLEET_ID = "fleet"  # the key chunk of a fleet's run (its control and data streams)
MAX_FLEET = 100_000  # plants: more is a typo, not a fleet
DEFAULT_BUCKETS = 16  # a sharded fleet's shard buckets (twinsync.fleet.shard), unless the fleet file or --buckets says
MAX_BUCKETS = 4096
MAX_TWINS = 64  # twin processes (workers) a sharded fleet starts with
_PLANT_KEYS = {"id", "seed", "set"}
#: CPU per plant and tick of each fleet process in real time (ms): bench/bench_fleet.py on the 2-CPU development host,
#: N = 1,000 at 100 Hz (issue 23); the estimate of :meth:`Fleet.capacity`.
PLANT_CPU_MS = {"evaluator": 4.5e-3, "twin": 2.7e-3, "proxy": 1.6e-3, "plant": 1.2e-3}
LATE_SHARE = 0.1  # the CPU share (of all CPUs) beyond which late ticks were measured (N = 400: 0.27 % late)


@dataclass(frozen=True)
class FleetPlant:
    """One plant of a fleet: its id (a key chunk), seed and dotted-key overrides of the run's configuration."""

    id: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Fleet:
    """N plants derived from one run configuration ``base`` (module docstring)."""

    base: RunConfig
    plants: tuple[FleetPlant, ...]
    #: sharded (twinsync.fleet.shard): the cloud and twin streams per bucket, ``twins`` worker processes at the start;
    #: None: one twin process, one cloud stream
    buckets: int | None = None
    twins: int = 1

    def __post_init__(self) -> None:
        from twinsync.wire.messages import check_id

        for name, v, hi in (("buckets", self.buckets, MAX_BUCKETS), ("twins", self.twins, MAX_TWINS)):
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= hi:
                raise ConfigError(f"fleet.{name}", f"must be a whole number from 1 to {hi} (got {v!r})")
        if self.buckets is None and self.twins != 1:
            raise ConfigError("fleet.twins", "more than one twin process needs a sharded fleet (buckets)")
        n = len(self.plants)
        if not 1 <= n <= MAX_FLEET:
            raise ConfigError("fleet", f"must have 1 to {MAX_FLEET} plants (got {n})")
        seen: set[str] = set()
        for i, p in enumerate(self.plants):
            if isinstance(p.id, str) and len(p.id) > MAX_ID:
                raise ConfigError(f"fleet.plants[{i}].id", f"{len(p.id)} characters: at most {MAX_ID}")
            try:
                check_id(p.id, "plant id")
            except ValueError as exc:
                raise ConfigError(f"fleet.plants[{i}].id", str(exc)) from None
            if p.id in seen:
                raise ConfigError(f"fleet.plants[{i}].id", f"duplicate plant id {p.id!r}")
            if p.id == FLEET_ID:
                raise ConfigError(f"fleet.plants[{i}].id", f"{FLEET_ID!r} is the fleet's own key")
            seen.add(p.id)
            if isinstance(p.seed, bool) or not isinstance(p.seed, int) or p.seed < 0:
                raise ConfigError(f"fleet.plants[{i}].seed", f"must be a whole number >= 0 (got {p.seed!r})")
        cfgs = self.configs()
        ts, n0 = cfgs[0].plant.Ts, cfgs[0].n_samples
        for i, c in enumerate(cfgs):
            if c.twin.arch != cfgs[0].twin.arch or c.clock != cfgs[0].clock or c.namespace != cfgs[0].namespace:
                raise ConfigError(f"fleet.plants[{i}]", "twin.arch, clock and namespace must be the fleet's own "
                                  "(one twin process, one clock)")
            if c.plant.Ts != ts or c.n_samples != n0:
                raise ConfigError(f"fleet.plants[{i}]", f"Ts {c.plant.Ts:g} s and {c.n_samples} samples differ from "
                                  f"the first plant's ({ts:g} s, {n0}): a fleet is stepped together")

    @property
    def n(self) -> int:
        return len(self.plants)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(p.id for p in self.plants)

    def configs(self) -> list[RunConfig]:
        """Each plant's own run configuration (its id, seed and overrides over ``base``)."""
        out = []
        for i, p in enumerate(self.plants):
            cfg = replace(self.base, plant_id=p.id, seed=p.seed)
            if p.overrides:
                try:
                    cfg = cfg.with_overrides(dict(p.overrides))
                except ConfigError as exc:
                    raise ConfigError(f"fleet.plants[{i}].set.{exc.key}", exc.problem) from None
            out.append(cfg)
        return out

    @property
    def run(self) -> RunConfig:
        """The fleet run's own configuration: ``base`` keyed by :data:`FLEET_ID` (what the services' shells use)."""
        return replace(self.base, plant_id=FLEET_ID)

    def to_dict(self) -> dict[str, Any]:
        """The fleet file's data (every plant written out): ``{"plants": [{"id", "seed", "set"?}, ...]}``, and
        (sharded) ``buckets`` and ``twins``."""
        shard = {} if self.buckets is None else {"buckets": self.buckets, "twins": self.twins}
        return {**shard, "plants": [{"id": p.id, "seed": p.seed, **({"set": dict(p.overrides)} if p.overrides else {})}
                                    for p in self.plants]}

    def capacity(self, cpus: int) -> tuple[bool, str] | None:
        """None if ``cpus`` CPUs serve this fleet in real time, estimated from :data:`PLANT_CPU_MS`; else (whether
        they cannot at all -- a process, a sharded twin one of ``twins``, needing more CPU per tick than the sample
        time, or all of them more than the CPUs give -- or late ticks are to be expected, beyond
        :data:`LATE_SHARE`; the one line that says so)."""
        if self.base.clock != "realtime":
            return None  # lockstep: no deadline, the run only takes longer
        period = 1e3 * self.base.plant.Ts  # ms
        total = sum(PLANT_CPU_MS.values()) * self.n
        need = {p: c * self.n / (self.twins if p == "twin" else 1) for p, c in PLANT_CPU_MS.items()}
        busiest = max(need, key=need.__getitem__)
        said = (f"a fleet of {self.n} plants at {1 / self.base.plant.Ts:g} Hz needs ~{total:.1f} ms CPU per "
                f"{period:g} ms tick ({busiest} {need[busiest]:.1f} ms; per-plant costs measured by bench_fleet.py)")
        if need[busiest] > period or total > cpus * period:
            return True, f"{said}, more than {cpus} CPU(s) give"
        if total > LATE_SHARE * cpus * period:
            return False, f"{said}: {total / (cpus * period):.0%} of {cpus} CPU(s), expect late ticks"
        return None

    def sharded(self, buckets: int | None = None, twins: int = 1) -> Fleet:
        """This fleet sharded over ``twins`` worker processes in ``buckets`` buckets (default: the fleet's own, else
        :data:`DEFAULT_BUCKETS`)."""
        return replace(self, buckets=buckets if buckets is not None else self.buckets or DEFAULT_BUCKETS, twins=twins)

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def digest(self) -> str:
        """A short hash of the whole fleet (base configuration and plants): the services compare it at start."""
        data = {"base": self.base.to_dict(), **self.to_dict()}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def fleet_of_size(base: RunConfig, n: int) -> Fleet:
    """N plants ``p0..p{N-1}`` with seeds ``base.seed + i`` (ConfigError for N < 1)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError("fleet", f"must be a whole number >= 1 (got {n!r})")
    return Fleet(base, tuple(FleetPlant(f"p{i}", base.seed + i) for i in range(n)))


def fleet_from_dict(base: RunConfig, data: dict[str, Any], source: str = "fleet") -> Fleet:
    """A fleet from a fleet file's data: ``{"n": N}`` or ``{"plants": [...]}`` (module docstring)."""
    unknown = set(data) - {"n", "plants", "buckets", "twins"}
    if unknown:
        raise ConfigError(sorted(unknown)[0], f"unknown key in {source} (known here: n, plants, buckets, twins)")
    shard = {k: data[k] for k in ("buckets", "twins") if k in data}
    if shard:
        rest = {k: v for k, v in data.items() if k not in shard}
        if "buckets" not in shard:
            shard["buckets"] = DEFAULT_BUCKETS
        return replace(fleet_from_dict(base, rest, source), **shard)
    if ("n" in data) == ("plants" in data):
        raise ConfigError("", f"{source} needs one of n or plants")
    if "n" in data:
        return fleet_of_size(base, data["n"])
    plants = data["plants"]
    if not isinstance(plants, list):
        raise ConfigError("plants", f"must be a list of tables (in {source})")
    out = []
    for i, p in enumerate(plants):
        key = f"plants[{i}]"
        if not isinstance(p, dict):
            raise ConfigError(key, f"must be a table (in {source})")
        if extra := set(p) - _PLANT_KEYS:
            known = ", ".join(sorted(_PLANT_KEYS))
            raise ConfigError(f"{key}.{sorted(extra)[0]}", f"unknown key (known here: {known})")
        if "id" not in p:
            raise ConfigError(f"{key}.id", f"missing (in {source})")
        over = p.get("set", {})
        if not isinstance(over, dict):
            raise ConfigError(f"{key}.set", "must be a table of dotted keys")
        out.append(FleetPlant(p["id"], p.get("seed", base.seed + i), tuple(sorted(_flat(over).items()))))
    return Fleet(base, tuple(out))


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"network": {"loss": 0.1}}`` and ``{"network.loss": 0.1}`` alike as dotted keys."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k not in ("netem",):
            out.update(_flat(v, f"{key}."))
        else:
            out[key] = v
    return out


def load_fleet(base: RunConfig, path: str | Path) -> Fleet:
    """A fleet file (TOML), checked whole; ConfigError (one line) naming the key and the file."""
    p = Path(path)
    data = toml_input.read(p, "fleet file")
    try:
        return fleet_from_dict(base, data, source=f"fleet file {p}")
    except ConfigError as exc:
        raise ConfigError(exc.key, f"{exc.problem} (in {p})" if str(p) not in exc.problem else exc.problem) from None


__all__ = ["DEFAULT_BUCKETS", "FLEET_ID", "Fleet", "FleetPlant", "LATE_SHARE", "MAX_BUCKETS", "MAX_FLEET",
           "MAX_TWINS", "PLANT_CPU_MS", "fleet_from_dict", "fleet_of_size", "load_fleet"]
