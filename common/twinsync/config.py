"""The run configuration: one typed, frozen :class:`RunConfig` for every command and service.

Every default of a run lives here, once, as a dataclass field default. A configuration is read from TOML
(``--config FILE``), single fields are overridden with dotted keys (``--set network.delay_s=0.1`` or the
named flags), and it is written back as TOML (``twinsync config show``); the round trip is exact. Unknown
keys, wrong types and out-of-range values are refused with a :class:`ConfigError` naming the key::

    seed = 0
    clock = "realtime"          # realtime | lockstep
    [plant]                     # ball and beam (CTMS parameters, SI units) and its sampling
    L = 1.0
    [noise]
    measurement_var = 1e-3
    [controller]                # the plant's local controller
    structure = "pid"           # pid | pd-filtered
    [scenario]
    duration_s = 50.0
    [[scenario.steps]]
    t = 0.0
    value = 1.0
    [network]
    delay_s = 0.040
    [twin]
    arch = "kalman"
    [[faults]]                  # plant faults from a time on (twinsync.plant.faults)
    kind = "actuator-gain"
    t_s = 30.0
    value = 0.7
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from twinsync import toml_input
from twinsync.errors import ConfigError
from twinsync.link.netem import NetemProfile, load_profile

if TYPE_CHECKING:
    import numpy as np  # imported where used: naming a configuration (CLI help, checks) needs no numpy

CLOCKS = ("realtime", "lockstep")
MAX_ID = 64  # characters of a namespace or a plant id (a chunk of every key and of file names)
CONTROLLER_STRUCTURES = ("pid", "pd-filtered")


def _need(ok: bool, key: str, problem: str) -> None:
    if not ok:
        raise ConfigError(key, problem)


def _positive(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _need(math.isfinite(v) and v > 0, n, f"must be > 0 (got {v})")


def _non_negative(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _need(math.isfinite(v) and v >= 0, n, f"must be >= 0 (got {v})")


# ---- sections ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlantConfig:
    """``[plant]``: the ball and beam's physical parameters (CTMS defaults, SI units) and its sampling."""

    m: float = 0.111  # ball mass, kg
    R: float = 0.015  # ball radius, m
    d: float = 0.03  # lever arm offset, m
    g: float = 9.8  # gravity, m/s^2
    L: float = 1.0  # beam length, m (the beam spans 0 <= r <= L)
    J: float = 9.99e-6  # ball moment of inertia, kg m^2
    theta_max: float = 0.5  # gear angle saturation, rad
    servo_tau: float = 0.0  # servo first-order lag, s (0: ideal servo)
    Ts: float = 0.01  # sample period, s
    dt: float = 0.001  # internal RK4 step, s

    def __post_init__(self) -> None:
        _positive(self, "m", "R", "d", "g", "L", "J", "theta_max", "Ts", "dt")
        _non_negative(self, "servo_tau")
        n = round(self.Ts / self.dt)
        _need(n >= 1 and abs(n * self.dt - self.Ts) <= 1e-9 * self.Ts, "Ts",
              f"must be a whole multiple of dt (Ts {self.Ts} s, dt {self.dt} s)")
        _need(self.d <= self.L, "d", f"the lever arm must not exceed the beam length (d {self.d}, L {self.L})")

    @property
    def substeps(self) -> int:
        """RK4 steps per sample."""
        return round(self.Ts / self.dt)

    @property
    def acceleration_gain(self) -> float:
        """Linearised r'' per rad of gear angle (m/s^2/rad): -m g d / (L (J/R^2 + m)), ~ -0.21 by default."""
        return -self.m * self.g * self.d / (self.L * (self.J / self.R**2 + self.m))


@dataclass(frozen=True)
class NoiseConfig:
    """``[noise]``: what the plant adds once per sample."""

    process_var: float = 5e-6  # variance of the ball-velocity noise, (m/s)^2
    measurement_var: float = 1e-3  # variance of the position measurement noise, m^2

    def __post_init__(self) -> None:
        _non_negative(self, "process_var", "measurement_var")


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: the plant's local controller, a structure and its gains.

    ``pid``: P and I on e = r_set - y, D on -y through a first-order filter ``tf`` (s); anti-windup by
    conditional integration (docs/science.md, "The local controller"). ``pd-filtered``: P and D both act on the
    measurement passed through a first-order low-pass of time constant ``filter_tau`` (s), as CTMS's Kp = Kd = 10 design
    needs with a noisy sensor; ``ki`` must be 0 and ``tf`` is unused.
    """

    structure: str = "pid"
    kp: float = 1.0  # rad per m of error
    ki: float = 0.02  # rad per m s
    kd: float = 3.5  # rad s per m
    tf: float = 0.7  # pid: derivative filter time constant, s
    filter_tau: float = 0.0  # pd-filtered: measurement filter time constant, s

    def __post_init__(self) -> None:
        _need(self.structure in CONTROLLER_STRUCTURES, "structure",
              f"unknown structure {self.structure!r} (known: {', '.join(CONTROLLER_STRUCTURES)})")
        _non_negative(self, "kp", "ki", "kd", "tf", "filter_tau")
        if self.structure == "pd-filtered":
            _need(self.ki == 0, "ki", "must be 0 for structure pd-filtered (a PD has no integral action)")
            _need(self.filter_tau > 0, "filter_tau", "must be > 0 for structure pd-filtered")


@dataclass(frozen=True)
class Step:
    """A setpoint step: ``value`` (m) from time ``t`` (s) on, replacing earlier steps."""

    t: float
    value: float

    def __post_init__(self) -> None:
        _non_negative(self, "t")
        _need(math.isfinite(self.value), "value", f"must be finite (got {self.value})")


@dataclass(frozen=True)
class Ramp:
    """A ramp added to the setpoint: ``slope`` (m/s) from time ``t`` (s) on."""

    t: float
    slope: float

    def __post_init__(self) -> None:
        _non_negative(self, "t")
        _need(math.isfinite(self.slope), "slope", f"must be finite (got {self.slope})")


def setpoint_at(steps: tuple[Step, ...], ramps: tuple[Ramp, ...], t: float) -> float:
    """The setpoint (m) at time t (s): the latest step's value, plus every ramp begun by t."""
    value = 0.0
    for s in steps:
        if t >= s.t:
            value = s.value
    for r in ramps:
        if t >= r.t:
            value += r.slope * (t - r.t)
    return value


INITIAL_STATES = ("fixed", "uniform", "normal")


@dataclass(frozen=True)
class InitialState:
    """``[scenario.initial_state]``: the ball's initial position and velocity drawn per run (``distribution``
    uniform or normal, of mean ``r_mean`` m and standard deviation ``r_sd`` m in position, mean 0 and ``v_sd`` m/s
    in velocity, independent; uniform: mean +- sqrt(3) sd; normal: cut at +-4 sd), or ``fixed``: the scenario's
    ``r0``, at rest. The twins are told the distribution (their start and velocity prior), never the draw."""

    distribution: str = "fixed"
    r_mean: float = 0.5  # m
    r_sd: float = 0.0  # m
    v_sd: float = 0.0  # m/s

    def __post_init__(self) -> None:
        _need(self.distribution in INITIAL_STATES, "distribution",
              f"unknown distribution {self.distribution!r} (known: {', '.join(INITIAL_STATES)})")
        _non_negative(self, "r_sd", "v_sd")

    @property
    def half_widths(self) -> float:
        """How many standard deviations the distribution reaches either side of its mean."""
        return math.sqrt(3.0) if self.distribution == "uniform" else 4.0

    def draw(self, rng: np.random.Generator) -> tuple[float, float]:
        """(r0 m, r0' m/s) drawn from ``rng`` (two numbers, position then velocity)."""
        import numpy as np

        if self.distribution == "uniform":
            x = rng.uniform(-1.0, 1.0, 2) * self.half_widths
        else:
            x = np.clip(rng.standard_normal(2), -self.half_widths, self.half_widths)
        return self.r_mean + self.r_sd * float(x[0]), self.v_sd * float(x[1])


@dataclass(frozen=True)
class ScenarioConfig:
    """``[scenario]``: the setpoint profile, duration and initial condition (default: the paper's)."""

    name: str = "paper"
    duration_s: float = 50.0
    r0: float = 0.0  # initial ball position, m (at rest), unless initial_state draws it
    steps: tuple[Step, ...] = (Step(0.0, 1.0),)
    ramps: tuple[Ramp, ...] = (Ramp(25.0, 0.01),)
    dither: float = 0.0  # amplitude of a PRBS added to the gear command, rad (identification)
    dither_period_s: float = 0.1  # PRBS minimum hold time, s
    initial_state: InitialState = field(default_factory=InitialState)  # fixed: r0, at rest

    def __post_init__(self) -> None:
        _need(bool(self.name.strip()), "name", "must not be empty")
        _positive(self, "duration_s", "dither_period_s")
        _non_negative(self, "dither")
        _need(math.isfinite(self.r0), "r0", f"must be finite (got {self.r0})")
        # steps and ramps after the end are allowed: shortening a scenario (--duration) cuts them off

    def n_samples(self, Ts: float) -> int:
        return int(round(self.duration_s / Ts))

    def setpoint(self, t: float) -> float:
        """Setpoint (m) at time t (s)."""
        return setpoint_at(self.steps, self.ramps, t)

    def setpoints(self, Ts: float) -> np.ndarray:
        """Setpoint at every sample k Ts, k = 0..n-1 (m): :meth:`setpoint` of each, vectorised (the same float
        operations in the same order, so the same values)."""
        import numpy as np

        t = np.arange(self.n_samples(Ts)) * Ts
        value = np.zeros_like(t)
        for s in self.steps:
            value = np.where(t >= s.t, s.value, value)
        for r in self.ramps:
            value = np.where(t >= r.t, value + r.slope * (t - r.t), value)
        return value

    def with_duration(self, duration_s: float) -> ScenarioConfig:
        return replace(self, duration_s=duration_s)


@dataclass(frozen=True)
class FaultConfig:
    """A ``[[faults]]`` table: a plant fault of ``kind`` from time ``t_s`` on (see :mod:`twinsync.plant.faults`)."""

    kind: str
    t_s: float
    value: float = 0.0  # the kind's parameter: a factor (mass, actuator-gain) or a bias (sensor-bias, m)

    def __post_init__(self) -> None:
        from twinsync.plant.faults import FAULTS

        _need(self.kind in FAULTS, "kind", f"unknown fault {self.kind!r} (known: {', '.join(FAULTS)})")
        _non_negative(self, "t_s")
        _need(math.isfinite(self.value), "value", f"must be finite (got {self.value})")
        if self.kind == "mass":
            _need(self.value > 0, "value", f"a mass factor must be > 0 (got {self.value})")
        elif self.kind == "actuator-gain":
            _need(self.value >= 0, "value", f"an actuator gain factor must be >= 0 (got {self.value})")


@dataclass(frozen=True)
class NetworkConfig:
    """``[network]``: the uplink impairment (plant -> cloud), a model picked by name (``twinsync.link.impairment``).

    ``bernoulli`` (the paper's): a fixed delay ``delay_s`` and independent loss ``loss``. ``netem``: the link is
    ``[network.netem]``, a whole :class:`~twinsync.link.netem.NetemProfile` (netem's parameters in SI units: jitter,
    bursty loss, reordering, duplication, corruption, a rate, outages); ``delay_s`` and ``loss`` are then not
    used. ``profile`` names the built-in profile (``configs/net/``) or file that ``[network.netem]`` was loaded
    from: reading a configuration with a profile fills the table with the profile's values, then the keys
    written in it (so a file may say ``profile = "wifi-bursty"`` and change one field).
    """

    model: str = "bernoulli"  # bernoulli (fixed delay + independent loss, the paper's) | netem
    delay_s: float = 0.040  # bernoulli: one-way delay, s
    loss: float = 0.025  # bernoulli: loss probability, [0, 1)
    profile: str = ""  # netem: the profile [network.netem] was loaded from (a label), "" if none
    netem: NetemProfile = field(default_factory=NetemProfile)  # netem: the link

    def __post_init__(self) -> None:
        from twinsync.link.impairment import IMPAIRMENTS

        _need(self.model in IMPAIRMENTS, "model", f"unknown model {self.model!r} (known: {', '.join(IMPAIRMENTS)})")
        _non_negative(self, "delay_s")
        _need(0.0 <= self.loss < 1.0, "loss", f"must be in [0, 1) (got {self.loss:g}): a run's link passes packets "
              "(`twinsync net set loss=100%` cuts a running one)" if self.loss >= 1 else
              f"must be in [0, 1) (got {self.loss:g})")

    def link(self) -> NetemProfile:
        """The uplink as a netem profile (``bernoulli``: exactly its delay and loss, the same fates)."""
        from twinsync.link.impairment import IMPAIRMENTS

        return IMPAIRMENTS[self.model](self)

    @property
    def mean_delay_s(self) -> float:
        """The link's base one-way delay, s (netem: ``delay_s`` of the profile, before jitter)."""
        return self.link().delay_s

    @property
    def loss_rate(self) -> float:
        """The link's long-run loss probability (netem: the loss model's stationary rate, outages aside)."""
        from twinsync.link.netem import expected_loss_rate

        return expected_loss_rate(self.link())

    def label(self) -> str:
        """One phrase for titles: ``delay 40 ms, loss 2.5%`` or ``netem wifi-bursty (delay 10 ms, loss 3.0%)``."""
        base = f"delay {self.mean_delay_s * 1000:g} ms · loss {self.loss_rate:.1%}"
        return base if self.model == "bernoulli" else f"netem {self.profile or 'profile'} ({base})"

    @staticmethod
    def resolve_profile(data: dict[str, Any]) -> dict[str, Any]:
        """A ``[network]`` table with its ``profile`` loaded: ``[network.netem]`` = the profile's values, then the
        table's own keys; ``model`` netem unless given. Unchanged without a profile."""
        name = data.get("profile")
        if not name or not isinstance(name, str):
            return data
        try:
            base = load_profile(name).to_dict()
        except ConfigError as exc:
            raise ConfigError("network.profile", exc.problem) from None
        own = data.get("netem", {})
        _need(isinstance(own, dict), "network.netem", f"must be a table (got {own!r})")
        return {"model": "netem", **data, "netem": {**base, **own}}


KNOWLEDGE = ("honest", "oracle")


@dataclass(frozen=True)
class TwinConfig:
    """``[twin]``: the cloud twin's architecture (a name or the paper's numeral) and its settings.

    ``knowledge``: ``honest`` (the default) gives a twin only what a cloud can know -- the identified model with
    its noise model, the controller design (I) and the setpoint schedule where the architecture needs it;
    ``oracle`` also hands it the plant's true noise variances and initial position (labelled in every table,
    to measure what that knowledge is worth).
    """

    arch: str = "kalman"
    tracking_bandwidth: float = 2.5  # pid-tracking (III): closed-loop bandwidth w, rad/s (poles at -w)
    knowledge: str = "honest"  # honest | oracle
    window: int = 64  # samples a twin keeps to re-filter late or reordered packets (older ones are dropped)
    stale_after_s: float = 0.5  # s: the twin flags its output stale when no packet has arrived for longer
    pair_window: int = 32768  # evaluator: samples of truth (or twin output) held at most awaiting the other
    # the fault detector's CUSUM threshold h (twinsync.monitor.fault): ln(3 * 3600 / (Ts alpha)) for at most
    # alpha = 0.1 false detections per hour at Ts = 10 ms (threshold_for), beside the sync alarm's z = 4
    fault_threshold: float = 16.2

    def __post_init__(self) -> None:
        _positive(self, "stale_after_s")
        _need(self.knowledge in KNOWLEDGE, "knowledge", f"must be one of {', '.join(KNOWLEDGE)} "
                                                        f"(got {self.knowledge!r})")
        _need(self.window >= 1, "window", f"must be >= 1 (got {self.window})")
        _need(self.fault_threshold > 0, "fault_threshold", f"must be > 0 (got {self.fault_threshold})")
        _need(self.pair_window >= 1, "pair_window", f"must be >= 1 (got {self.pair_window})")
        from twinsync.twins.names import resolve

        try:
            canonical = resolve(self.arch)
        except ValueError as exc:
            raise ConfigError("arch", str(exc)) from None
        object.__setattr__(self, "arch", canonical)
        _positive(self, "tracking_bandwidth")


@dataclass(frozen=True)
class LimitsConfig:
    """``[limits]``: what every consumer of samples accepts (the proxy, the twin, the evaluator); anything else is
    refused, counted and logged on ``/rejected`` (:mod:`twinsync.limits`). The sample-index window W of every
    stream is ``twin.window``.

    A position (measured, true, the twin's, the setpoint) is accepted within ``beam_multiple`` beam half-lengths
    of the pivot end (|y| <= beam_multiple L / 2: 50 m by default, far beyond any ball that stays near its beam,
    and beyond the paper scenario's ramped setpoint for over an hour); an input within the saturation
    ``plant.theta_max`` plus ``u_tolerance`` (rad); a sample time within ``t_tolerance`` (s) of k Ts; a true
    velocity within ``rdot_max`` (m/s); a link delay within ``delay_max`` (s).
    """

    beam_multiple: float = 100.0  # |y| <= beam_multiple * L / 2, m
    u_tolerance: float = 1e-9  # rad beyond plant.theta_max (rounding)
    t_tolerance: float = 1e-6  # s: |t - k Ts| at most this
    rdot_max: float = 100.0  # m/s: largest |true ball velocity|
    delay_max: float = 3600.0  # s: largest link delay a link event may report

    def __post_init__(self) -> None:
        _positive(self, "beam_multiple", "t_tolerance", "rdot_max", "delay_max")
        _non_negative(self, "u_tolerance")


@dataclass(frozen=True)
class LockstepConfig:
    """``[lockstep]``: the services' lockstep flow (no effect in real time, nor on any number of the run). The plant
    sends ``batch`` samples a message (the proxy and twin answer a batch with a batch) and runs at most ``window``
    samples ahead of the twin output the evaluator has taken (it grants credit as it takes batches in)."""

    batch: int = 256  # samples per message (B)
    window: int = 2048  # samples the plant may be ahead of the evaluator (W >= B)

    def __post_init__(self) -> None:
        from twinsync.wire.messages import MAX_BATCH

        _need(type(self.batch) is int and 1 <= self.batch <= MAX_BATCH, "batch",
              f"must be an int from 1 to {MAX_BATCH} (got {self.batch!r})")
        _need(type(self.window) is int and self.batch <= self.window <= 10**6, "window",
              f"must be an int from batch ({self.batch}) to 1000000 (got {self.window!r})")


@dataclass(frozen=True)
class OpcuaEdgeConfig:
    """``[edge.opcua]``: the OPC UA server ``twinsync edge opcua`` feeds the run from (:mod:`twinsync.edge.opcua`).
    Node ids in OPC UA's string form (``ns=2;s=twinsync.u``); ``r``, ``rdot``, ``setpoint``, ``off_beam``: the
    truth's nodes (all four, or none: no truth). ``security``: ``None`` or ``Basic256Sha256`` (sign and encrypt,
    with ``certificate`` / ``private_key``, this client's, and ``server_certificate``, the one the server must
    present). ``password_file``: a file holding the password of ``user`` (not the password itself: the run's
    configuration goes into its start message and its log). ``jitter``: how far (a fraction of Ts) a source timestamp
    may be off its sample's grid point; ``timeout_s``: connect and request time-out, s; ``give_up_s``: the run ends
    (incomplete) when no sample came for this long, s."""

    endpoint: str = "opc.tcp://127.0.0.1:4840/twinsync/"
    u: str = "ns=2;s=twinsync.u"
    y: str = "ns=2;s=twinsync.y"
    r: str = ""
    rdot: str = ""
    setpoint: str = ""
    off_beam: str = ""
    security: str = "None"
    certificate: str = ""
    private_key: str = ""
    server_certificate: str = ""
    user: str = ""
    password_file: str = ""
    jitter: float = 0.25
    timeout_s: float = 5.0
    give_up_s: float = 10.0

    def __post_init__(self) -> None:
        _need(self.endpoint.startswith("opc.tcp://"), "endpoint", f"must be opc.tcp://HOST:PORT[/PATH] "
              f"(got {self.endpoint!r})")
        for key in ("u", "y"):
            _need(bool(getattr(self, key)), key, "must name a node id, e.g. ns=2;s=twinsync.u")
        truth = [bool(self.r), bool(self.rdot), bool(self.setpoint), bool(self.off_beam)]
        _need(all(truth) or not any(truth), "r", "the truth's nodes are r, rdot, setpoint and off_beam: all or none")
        _need(self.security in OPCUA_SECURITY, "security", f"must be one of {', '.join(OPCUA_SECURITY)} "
              f"(got {self.security!r})")
        if self.security != "None":
            for key in ("certificate", "private_key", "server_certificate"):
                _need(bool(getattr(self, key)), key, f"security {self.security} needs a file here")
        _need(bool(self.user) or not self.password_file, "password_file", "a password needs a user")
        _need(0 < self.jitter < 0.5, "jitter", f"must be a fraction of Ts in (0, 0.5) (got {self.jitter})")
        _positive(self, "timeout_s", "give_up_s")

    @property
    def nodes(self) -> dict[str, str]:
        """Signal -> node id, of the nodes configured (u, y, and the truth's when given)."""
        return {s: v for s in ("u", "y", "r", "rdot", "setpoint", "off_beam") if (v := getattr(self, s))}

    @property
    def has_truth(self) -> bool:
        """The server has the truth's nodes (a simulated plant's); a PLC has u and y alone."""
        return bool(self.r)


OPCUA_SECURITY = ("None", "Basic256Sha256")


@dataclass(frozen=True)
class EdgeConfig:
    """``[edge]``: where a run's plant signals come from when an edge stands in for the simulated plant."""

    opcua: OpcuaEdgeConfig = field(default_factory=OpcuaEdgeConfig)


@dataclass(frozen=True)
class RealtimeConfig:
    """``[realtime]``: how the services are scheduled on the real-time clock (never in lockstep), as an operator of a
    real plant runs them (:mod:`twinsync.transport.scheduling` applies it at each service's start; not permitted: exit
    2).

    ``priority`` is the SCHED_FIFO priority (1..99) of the control path -- plant, proxy and twin, every thread --
    0 leaves them time-shared (the default). ``evaluator_priority`` is the evaluator's (below ``priority``: it is not
    on the control path; 0: time-shared) and ``evaluator_nice`` its nice value when time-shared (0..19). ``cpus`` and
    ``evaluator_cpus`` pin the control path and the evaluator to CPUs (affinity; empty: any).
    ``evaluator_receive_priority`` is the SCHED_FIFO priority of the evaluator's receive threads only (zenoh's network
    and receive threads and the callback thread, which stamp each arrival and queue it: the log's receipt times), up
    to ``priority``; 0: the evaluator's own. ``lock_memory`` locks
    each service's pages in RAM (mlockall: no page fault on the hot path). ``timer_slack_ns`` is every real-time
    service's timer slack (how late the kernel may end a timed sleep to group wake-ups; Linux's default is 50 µs,
    a SCHED_FIFO thread has none; 0: the kernel's default).
    """

    priority: int = 0  # SCHED_FIFO 1..99 of plant, proxy, twin; 0: off (time-shared, SCHED_OTHER)
    evaluator_priority: int = 0  # SCHED_FIFO of the evaluator, below priority; 0: time-shared
    evaluator_nice: int = 0  # the evaluator's nice value when time-shared, 0..19
    cpus: tuple[int, ...] = ()  # CPUs of plant, proxy, twin (empty: any)
    evaluator_cpus: tuple[int, ...] = ()  # CPUs of the evaluator (empty: any)
    evaluator_receive_priority: int = 0  # SCHED_FIFO of the evaluator's receive threads, up to priority; 0: its own
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE) in each real-time service
    timer_slack_ns: int = 1000  # ns, each real-time service's timer slack (0: the kernel's default, 50 µs)

    def __post_init__(self) -> None:
        _need(0 <= self.priority <= 99, "priority", f"must be from 1 to 99, or 0 for off (got {self.priority})")
        _need(0 <= self.evaluator_priority <= 99, "evaluator_priority",
              f"must be from 1 to 99, or 0 for time-shared (got {self.evaluator_priority})")
        _need(self.evaluator_priority == 0 or self.evaluator_priority < self.priority, "evaluator_priority",
              f"must be below priority ({self.priority}): the evaluator is not on the control path "
              f"(got {self.evaluator_priority})")
        _need(self.evaluator_receive_priority == 0 or self.evaluator_priority <= self.evaluator_receive_priority
              <= self.priority, "evaluator_receive_priority",
              f"must be from evaluator_priority ({self.evaluator_priority}) to priority ({self.priority}), or 0 for "
              f"the evaluator's own (got {self.evaluator_receive_priority})")
        _need(0 <= self.evaluator_nice <= 19, "evaluator_nice", f"must be from 0 to 19 (got {self.evaluator_nice})")
        for key in ("cpus", "evaluator_cpus"):
            cpus = getattr(self, key)
            _need(all(c >= 0 for c in cpus) and len(set(cpus)) == len(cpus), key,
                  f"must be distinct CPU numbers >= 0 (got {list(cpus)})")
        _need(0 <= self.timer_slack_ns <= 10**9, "timer_slack_ns",
              f"must be from 0 to 1000000000 ns (got {self.timer_slack_ns})")


@dataclass(frozen=True)
class IdentifyConfig:
    """``[identify]``: the closed-loop identification experiment (setpoint steps + a PRBS dither)."""

    duration_s: float = 300.0
    r0: float = 0.5  # m
    levels: tuple[float, ...] = (0.3, 0.7, 0.5, 0.2, 0.8, 0.4, 0.6, 0.3, 0.75, 0.5)  # setpoints, m, equal spans
    dither: float = 0.3  # PRBS amplitude on the gear command, rad
    dither_period_s: float = 0.1  # PRBS minimum hold, s
    # The fit is refused if its parameter uncertainty would cost the twin more than this fraction of its sync
    # error (twinsync.scoring.model_cost), unless accept_uncertain (then accepted with a warning).
    max_cost: float = 0.1
    accept_uncertain: bool = False

    def __post_init__(self) -> None:
        _need(math.isfinite(self.duration_s) and self.duration_s >= 30, "duration_s",
              f"must be >= 30 s (got {self.duration_s})")
        _need(math.isfinite(self.max_cost) and self.max_cost > 0, "max_cost",
              f"must be a fraction > 0 (got {self.max_cost})")
        _need(len(self.levels) > 0, "levels", "must hold at least one setpoint")
        _positive(self, "dither", "dither_period_s")

    def scenario(self) -> ScenarioConfig:
        period = self.duration_s / len(self.levels)
        return ScenarioConfig(name="identify", duration_s=self.duration_s, r0=self.r0, ramps=(),
                              steps=tuple(Step(i * period, v) for i, v in enumerate(self.levels)),
                              dither=self.dither, dither_period_s=self.dither_period_s)


@dataclass(frozen=True)
class RunConfig:
    """One run: its identity, clock and seed, and every section above."""

    seed: int = 0
    clock: str = "realtime"
    namespace: str = "twinsync"
    plant_id: str = "p0"
    plant: PlantConfig = field(default_factory=PlantConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    twin: TwinConfig = field(default_factory=TwinConfig)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    lockstep: LockstepConfig = field(default_factory=LockstepConfig)
    faults: tuple[FaultConfig, ...] = ()
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)  # scheduling on the real-time clock
    edge: EdgeConfig | None = None  # an edge's source (twinsync edge); None: none (written only when given)

    def __post_init__(self) -> None:
        from twinsync.wire.messages import check_id

        for i, f in enumerate(self.faults):
            _need(f.t_s < self.scenario.duration_s, f"faults[{i}].t_s",
                  f"{f.t_s:g} s is not within the run (0 to {self.scenario.duration_s:g} s)")
        _need(self.seed >= 0, "seed", f"must be >= 0 (got {self.seed})")
        ini, L = self.scenario.initial_state, self.plant.L
        if ini.distribution != "fixed":
            lo, hi = ini.r_mean - ini.half_widths * ini.r_sd, ini.r_mean + ini.half_widths * ini.r_sd
            _need(0.0 <= lo and hi <= L, "scenario.initial_state",
                  f"{ini.distribution} puts the ball outside the beam: r0 in [{lo:g}, {hi:g}] m, the beam spans "
                  f"0..{L:g} m")
        _need(self.clock in CLOCKS, "clock", f"must be one of {', '.join(CLOCKS)} (got {self.clock!r})")
        for key in ("namespace", "plant_id"):
            value = getattr(self, key)
            _need(not isinstance(value, str) or len(value) <= MAX_ID, key,
                  f"{len(value)} characters: at most {MAX_ID} (it is part of every key and file name of the run)")
            try:
                check_id(value, key.replace("_", " "))
            except ValueError as exc:
                raise ConfigError(key, str(exc)) from None

    @property
    def n_samples(self) -> int:
        return self.scenario.n_samples(self.plant.Ts)

    @property
    def reference(self) -> str:
        """What the twin's output is scored against: ``"truth"``, the plant's true position r; ``"measured"``, its
        measured position y, in a run fed by an edge with no truth (a PLC's u and y alone: the paper's |y - y'|,
        measurement noise included), said so in the run's result."""
        return "measured" if self.edge is not None and not self.edge.opcua.has_truth else "truth"

    def initial_state(self) -> tuple[float, float]:
        """(r0 m, r0' m/s) of the run: the scenario's r0 at rest, or its ``initial_state`` drawn on the run seed's
        stream ``initial-state``."""
        ini = self.scenario.initial_state
        if ini.distribution == "fixed":
            return self.scenario.r0, 0.0
        from twinsync.seeds import rng_for

        return ini.draw(rng_for(self.seed, "initial-state"))

    # ---- conversions ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain data (TOML/JSON-ready): tuples as lists, nested sections as tables; a bernoulli link's unused
        netem fields (the default profile, no profile name) are left out (reading fills them in again)."""
        d = _plain(self)
        net = self.network
        if net.model == "bernoulli" and not net.profile and net.netem == NetemProfile():
            del d["network"]["profile"], d["network"]["netem"]
        if self.scenario.initial_state == InitialState():
            del d["scenario"]["initial_state"]
        if self.edge is None:
            del d["edge"]
        return d

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        if isinstance(data.get("network"), dict):
            data = {**data, "network": NetworkConfig.resolve_profile(data["network"])}
        return build_section(cls, data, "")

    def with_network_profile(self, name: str) -> RunConfig:
        """A copy whose uplink is the netem profile ``name`` (built in, or a TOML file), loaded afresh."""
        data = self.to_dict()
        data["network"] = {"model": "netem", "profile": name}
        return RunConfig.from_dict(data)

    @classmethod
    def from_toml(cls, text: str, source: str = "config") -> RunConfig:
        """The configuration of a TOML text, read with bounds (:func:`twinsync.toml_input.loads`)."""
        return cls.from_dict(toml_input.loads(text, source))

    def with_overrides(self, overrides: dict[str, Any]) -> RunConfig:
        """A copy with dotted keys replaced (``{"network.delay_s": 0.1}``), validated whole."""
        data = self.to_dict()
        data["scenario"].setdefault("initial_state", _plain(self.scenario.initial_state))  # to_dict leaves it out
        for key, value in overrides.items():
            toml_input.check_bounds({key: value}, "")
            _set_dotted(data, key, _plain(value), self)
        return RunConfig.from_dict(data)

    def digest(self, *sections: str) -> str:
        """A short hash of the whole configuration, or of the named sections/keys (e.g. the model's inputs)."""
        d = self.to_dict()
        part = {s: d[s] for s in sections} if sections else d
        import hashlib  # here: loading OpenSSL costs a service that never asks a digest ~3 ms of start-up

        return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()[:16]

    def differences(self, other: RunConfig) -> list[str]:
        """Dotted keys whose values differ, e.g. ``["network.delay_s: 0.04 != 0.1"]``."""
        out: list[str] = []
        _diff(self.to_dict(), other.to_dict(), "", out)
        return out

    def summary(self) -> str:
        """One line for titles: seed, scenario, the link."""
        return f"seed {self.seed} · scenario {self.scenario.name} · {self.network.label()}"


#: The keys the model's identification depends on (its cache key).
MODEL_INPUTS = ("seed", "plant", "noise", "controller", "identify")

#: The model cache's bound (:mod:`twinsync.studies.model_cache`: identified models, noise fits, bounds): at most this
# many
#: MB of entries, the least recently used pruned first; ``$TWINSYNC_CACHE_MAX_MB`` overrides it.
CACHE_MAX_MB = 64.0


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> RunConfig:
    """The defaults, updated from a TOML file and then by dotted-key overrides; ConfigError names the key."""
    if path is None:
        cfg = RunConfig()
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError("", f"config file {p} not found")
        data = toml_input.read(p, "config file")
        try:
            cfg = RunConfig.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(exc.key, f"{exc.problem} (in {p})") from None
    return cfg.with_overrides(overrides) if overrides else cfg


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"network.delay_s=0.1"`` -> ("network.delay_s", 0.1): the value read as TOML, else as a string."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError("", f"expected KEY=VALUE (got {text!r})")
    try:
        return key, tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()
    except RecursionError:
        raise ConfigError(key, f"nested too deeply (at most {toml_input.MAX_DEPTH} levels)") from None


# ---- the strict converter ------------------------------------------------------------------------------
def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _join(prefix: str, key: str) -> str:
    if key.startswith("["):
        return f"{prefix}{key}"
    return f"{prefix}.{key}" if prefix else key


_TYPE_NAMES = {int: "a whole number", float: "a number", str: "a string", bool: "true or false"}


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        _need(isinstance(value, dict), key, f"must be a table (got {value!r})")
        return build_section(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        _need(isinstance(value, (list, tuple)), key, f"must be a list (got {value!r})")
        return tuple(_convert(args[0], x, f"{key}[{i}]") for i, x in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if value is None else _convert(args[0], value, key)
    if tp is float:
        _need(isinstance(value, (int, float)) and not isinstance(value, bool), key,
              f"must be {_TYPE_NAMES[float]} (got {value!r})")
        _need(math.isfinite(value), key, f"must be finite (got {value!r})")
        return float(value)
    if tp is int:
        _need(isinstance(value, int) and not isinstance(value, bool), key,
              f"must be {_TYPE_NAMES[int]} (got {value!r})")
        return value
    if tp is bool:
        _need(isinstance(value, bool), key, f"must be {_TYPE_NAMES[bool]} (got {value!r})")
        return value
    if tp is str:
        _need(isinstance(value, str), key, f"must be {_TYPE_NAMES[str]} (got {value!r})")
        return value
    raise TypeError(f"unsupported config type {tp!r} at {key}")  # a programming error, not input


@functools.cache
def _schema(cls: type) -> tuple[dict[str, Any], frozenset[str]]:
    """A section class's field types and init keys (fixed per class: a third of reading a configuration when
    evaluated each time, bench/bench_montecarlo.py's TOML per point)."""
    return typing.get_type_hints(cls), frozenset(f.name for f in fields(cls) if f.init)


def build_section(cls: type, data: dict[str, Any], prefix: str) -> Any:
    """A configuration section of type ``cls`` from plain data, checked strictly; keys named under ``prefix``."""
    hints, known = _schema(cls)
    for key in data:
        if key not in known:
            raise ConfigError(_join(prefix, key), f"unknown key (known here: {', '.join(sorted(known))})")
    kwargs = {k: _convert(hints[k], v, _join(prefix, k)) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:  # a section's own check names its own key: put the section in front
        raise ConfigError(_join(prefix, exc.key) if exc.key else prefix, exc.problem) from None


def _set_dotted(data: dict[str, Any], key: str, value: Any, schema: Any) -> None:
    """Replace the dotted ``key`` in ``data`` (the plain form of ``schema``, a configuration); an unknown key or
    section is named with the keys known at its level, as in a file."""
    parts = key.split(".")
    node, obj = data, schema
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if not isinstance(child, dict):
            problem = "is not a section" if child is not None else f"unknown section ({_known_here(node, obj)})"
            raise ConfigError(".".join(parts[: i + 1]), problem)
        node, obj = child, getattr(obj, part, None)
    if parts[-1] not in node:
        raise ConfigError(key, f"unknown key ({_known_here(node, obj)})")
    node[parts[-1]] = value


def _known_here(node: dict[str, Any], obj: Any) -> str:
    """"known here: ..." of one level: the fields of its section ``obj`` (those of a file), else ``node``'s keys."""
    known = {f.name for f in fields(obj) if f.init} if is_dataclass(obj) else set(node)
    return f"known here: {', '.join(sorted(known))}"


def _diff(a: Any, b: Any, prefix: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(a.keys() | b.keys()):
            _diff(a.get(k), b.get(k), _join(prefix, k), out)
    elif a != b:
        out.append(f"{prefix}: {a!r} != {b!r}")


__all__ = ["CACHE_MAX_MB", "CLOCKS", "CONTROLLER_STRUCTURES", "ConfigError", "ControllerConfig", "EdgeConfig",
           "FaultConfig", "INITIAL_STATES", "IdentifyConfig", "InitialState", "KNOWLEDGE", "LimitsConfig",
           "LockstepConfig", "MODEL_INPUTS", "NetworkConfig", "NoiseConfig", "OpcuaEdgeConfig", "PlantConfig", "Ramp",
           "RealtimeConfig", "RunConfig",
           "ScenarioConfig", "Step", "TwinConfig", "build_section", "load_config", "parse_assignment", "setpoint_at"]
