"""Issue 8: twins that know only what a cloud can know (honest vs oracle), the Kalman twin that never throws
usable data away (rewind and re-filter within a window), the packet checks, and III+ (pid-feedforward)."""

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are

from twinsync.config import NoiseConfig, Ramp, RunConfig, ScenarioConfig, Step, TwinConfig
from twinsync.link.impairment import Packet
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import ARCHITECTURES, PRIOR_VELOCITY_VAR, SetpointSchedule, TwinContext, make_twin
from twinsync.twins.gate import MAX_ABS
from twinsync.twins.linear2 import Coeffs, Kalman2, advance, output
from twinsync.twins.noise_model import dare_filter, innovations_gain, noise_from_model, steady_state
from twinsync.twins.pid_tracking import PidFeedforwardTwin, PidTrackingTwin, feedforward_bandwidth

Ts = 0.01
K_GAIN = -0.21
DI_A = np.array([[1.0, Ts], [0.0, 1.0]])
DI_C = np.array([[1.0, 0.0]])


def innovations_model(q: float, r: float, a=(-2.0, 1.0), gain: float = K_GAIN) -> IdentifiedModel:
    """The ARMAX model that is exactly the steady-state Kalman predictor of a plant with A(q) = 1 + a1 q^-1 +
    a2 q^-2, velocity noise q and measurement noise r: C(z) = det(zI - (A - K C)), noise_var = S."""
    base = IdentifiedModel(Ts=Ts, a=a, b=(gain * Ts**2 / 2, gain * Ts**2 / 2), c=(0.0, 0.0), noise_var=1.0)
    A, _, C = base.physical()
    _, K, S = steady_state(A, C, q, r)
    c = np.real(np.poly(np.linalg.eigvals(A - np.outer(K, C[0]))))
    return IdentifiedModel(Ts=Ts, a=a, b=base.b, c=(float(c[1]), float(c[2])), noise_var=S)


PAPER_MODEL = innovations_model(5e-6, 1e-3)  # the paper's plant, exactly


def packets_of(n: int, seed: int = 0, u_scale: float = 0.2) -> list[Packet]:
    """n plant samples of the exact model: a double integrator, velocity noise 5e-6, measurement noise 1e-3."""
    rng = np.random.default_rng(seed)
    A, B, C = PAPER_MODEL.physical()
    x = np.array([0.3, 0.0])
    out = []
    for k in range(n):
        u = float(u_scale * np.sin(0.05 * k) + 0.05 * rng.standard_normal())
        out.append(Packet(k, k * Ts, u, float(C[0] @ x + math.sqrt(1e-3) * rng.standard_normal())))
        x = A @ x + B[:, 0] * u + np.array([0.0, math.sqrt(5e-6) * rng.standard_normal()])
    return out


# ---- knowledge: what the context carries ---------------------------------------------------------------
def test_an_honest_context_carries_no_noise_and_no_r0():
    cfg = RunConfig(scenario=ScenarioConfig(r0=0.4))
    honest = TwinContext.of_run(cfg, PAPER_MODEL)
    assert honest.settings.knowledge == "honest" and not honest.oracle
    assert honest.noise is None and honest.r0 is None
    assert not hasattr(honest, "scenario")  # the scenario is reduced to its setpoints: no r0 to read
    assert not hasattr(honest.setpoints, "r0")
    oracle = TwinContext.of_run(cfg.with_overrides({"twin.knowledge": "oracle"}), PAPER_MODEL)
    assert oracle.oracle and oracle.noise == cfg.noise and oracle.r0 == 0.4
    with pytest.raises(ValueError, match="must not carry"):
        TwinContext(model=PAPER_MODEL, noise=NoiseConfig())
    with pytest.raises(ValueError, match="must not carry"):
        TwinContext(model=PAPER_MODEL, r0=0.0)
    with pytest.raises(ValueError, match="needs the plant's noise"):
        TwinContext(model=PAPER_MODEL, settings=TwinConfig(knowledge="oracle"))


def test_the_setpoint_schedule_is_the_scenarios_bit_for_bit():
    sc = ScenarioConfig(steps=(Step(0.0, 0.3), Step(2.5, 0.8)), ramps=(Ramp(1.0, 0.01), Ramp(3.0, -0.02)))
    sched = SetpointSchedule.of(sc)
    for t in np.arange(0.0, 5.0, Ts / 3):
        assert sched.setpoint(float(t)) == sc.setpoint(float(t))
    assert SetpointSchedule().setpoint(30.0) == ScenarioConfig().setpoint(30.0)


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_honest_twins_do_not_depend_on_the_plants_noise_or_r0(arch):
    """Two runs that differ only in the plant's true noise and initial position give an honest twin the same
    context, hence the same outputs for the same packets; an oracle twin sees the difference."""
    a = RunConfig(scenario=ScenarioConfig(r0=0.0))
    b = RunConfig(scenario=ScenarioConfig(r0=0.6), noise=NoiseConfig(process_var=1e-4, measurement_var=1e-2))
    pkts = packets_of(300)

    def outputs(cfg):
        twin = make_twin(arch, TwinContext.of_run(cfg, PAPER_MODEL))
        ys = []
        for k in range(300):
            if k >= 3:
                twin.receive(pkts[k - 3])
            ys.append(twin.step(k))
        return np.array(ys)

    assert np.array_equal(outputs(a), outputs(b))
    oracle = {"twin.knowledge": "oracle"}
    assert not np.array_equal(outputs(a.with_overrides(oracle)), outputs(b.with_overrides(oracle)))


# ---- Q and R from the identified noise model -----------------------------------------------------------
@pytest.mark.parametrize("rho", [1e-12, 1e-8, 5e-3, 1.0, 1e3])
def test_the_doubling_dare_matches_scipy(rho):
    for A in (DI_A, PAPER_MODEL.physical()[0], innovations_model(1e-5, 1e-3, a=(-1.999, 0.9991)).physical()[0]):
        P = dare_filter(A, DI_C, rho, 1.0)
        ref = solve_discrete_are(A.T, DI_C.T, np.diag([0.0, rho]), np.array([[1.0]]))
        assert np.allclose(P, ref, rtol=1e-7, atol=1e-14 * np.abs(ref).max())


@pytest.mark.parametrize(("q", "r", "a"), [(5e-6, 1e-3, (-2.0, 1.0)), (5e-7, 1e-5, (-2.0, 1.0)),
                                          (1e-4, 1e-2, (-2.0, 1.0)), (5e-6, 1e-3, (-1.9995, 0.9995)),
                                          (5e-6, 1e-3, (-2.0002, 1.0002))])
def test_q_and_r_are_recovered_from_an_exact_innovations_model(q, r, a):
    model = innovations_model(q, r, a)
    fit = noise_from_model(model)
    assert fit.q == pytest.approx(q, rel=1e-6) and fit.r == pytest.approx(r, rel=1e-6)
    assert fit.mismatch < 1e-6
    A, _, C = model.physical()
    _, K, S = steady_state(A, C, fit.q, fit.r)
    assert S == pytest.approx(model.noise_var, rel=1e-12)  # S reproduced exactly
    assert np.allclose(K, innovations_gain(model), rtol=1e-6)


def test_the_innovations_gain_reads_the_polynomials():
    """K_c = [c1 - a1, c2 - a2] in observer-canonical form: the model's own one-step predictor, run as a state
    space, gives the same residuals as (A y - B u) / C."""
    from scipy import signal

    m = innovations_model(5e-6, 1e-3)
    rng = np.random.default_rng(1)
    u, y = rng.standard_normal(400), np.cumsum(np.cumsum(rng.standard_normal(400))) * 1e-3
    eps_ref = signal.lfilter([1.0], [1.0, *m.c], signal.lfilter([1.0, *m.a], [1.0], y)
                             - signal.lfilter([0.0, *m.b], [1.0], u))
    A, B, C = m.physical()
    K = innovations_gain(m)
    x, eps = np.zeros(2), np.empty(400)
    for k in range(400):
        eps[k] = y[k] - C[0] @ x
        x = A @ x + B[:, 0] * u[k] + K * eps[k]
    assert np.allclose(eps, eps_ref, atol=1e-9)


def test_the_honest_kalman_uses_the_derived_noise_and_the_oracle_the_true_one():
    honest = make_twin("kalman", TwinContext(model=PAPER_MODEL))
    fit = noise_from_model(PAPER_MODEL)
    assert honest.noise_fit == fit
    assert np.array_equal(honest.kf.Q, np.diag([0.0, fit.q])) and honest.kf.R[0, 0] == fit.r
    oracle = make_twin("kalman", TwinContext.oracle_of(PAPER_MODEL, NoiseConfig(2e-6, 3e-3)))
    assert np.array_equal(oracle.kf.Q, np.diag([0.0, 2e-6])) and oracle.kf.R[0, 0] == 3e-3


# ---- the start: no r0 ----------------------------------------------------------------------------------
def test_the_honest_kalman_starts_at_its_first_measurement():
    twin = make_twin("kalman-nowcast", TwinContext(model=PAPER_MODEL))
    assert twin.step(0) == 0.0 and twin.step(1) == 0.0  # nothing received: the diffuse prior's mean
    twin.receive(Packet(2, 0.02, 0.1, 0.37))
    assert twin.step(2) == 0.37
    assert np.array_equal(twin.kf.x[:, 0], [0.37, 0.0])
    assert np.array_equal(twin.kf.P, np.diag([twin.noise_fit.r, PRIOR_VELOCITY_VAR]))


@pytest.mark.parametrize("arch", ["controller-copy", "pid-tracking", "pid-feedforward"])
def test_honest_model_twins_idle_at_zero_until_the_first_packet_then_start_there(arch):
    twin = make_twin(arch, TwinContext(model=PAPER_MODEL))
    assert [twin.step(k) for k in range(4)] == [0.0] * 4
    twin.receive(Packet(0, 0.0, 0.0, 0.42))
    assert np.array_equal(twin.model.x, [0.42, 0.0])  # the model starts at rest at the first received y
    assert twin.step(4) == 0.42


@pytest.mark.parametrize("arch", ["controller-copy", "pid-tracking", "pid-feedforward", "kalman"])
def test_oracle_twins_start_at_the_true_r0(arch):
    twin = make_twin(arch, TwinContext.oracle_of(PAPER_MODEL, r0=0.25))
    assert twin.step(0) == 0.25


# ---- the oracle keeps the behaviour before issue 8 ------------------------------------------------------
class _KalmanBefore8:
    """The Kalman twin as it was before issue 8 (in-order folding, later copies of a sample overwrite)."""

    def __init__(self, model: IdentifiedModel, q: float, r: float, r0: float):
        # the filter's arithmetic as the twin's (written out on floats; tests/test_twins.py holds it against
        # filterpy), so that this compares the folding bit for bit
        kf = Kalman2(Coeffs.of(model), q, r, np.array([[r0], [0.0]]), np.diag([r, 1e-4]))
        self.kf, self.u0, self.pending, self.newest, self.u_last = kf, model.u0, {}, -1, 0.0

    def receive(self, pkt: Packet) -> None:
        if pkt.k > self.newest:
            self.pending[pkt.k] = pkt

    def step(self, k: int) -> float:
        for j in sorted(self.pending):
            pkt = self.pending.pop(j)
            for _ in range(j - self.newest - 1):
                self.kf.predict(u=np.array([[self.u_last - self.u0]]))
            if self.newest >= 0:
                self.kf.predict(u=np.array([[self.u_last - self.u0]]))
            self.kf.update(np.array([[pkt.y]]))
            self.newest, self.u_last = j, pkt.u
        return float(self.kf.x[0, 0])


def test_the_oracle_kalman_is_the_kalman_before_issue_8_bit_for_bit():
    model = innovations_model(5e-6, 1e-3, a=(-1.9998, 0.9998))
    twin = make_twin("kalman", TwinContext.oracle_of(model, NoiseConfig(5e-6, 1e-3), r0=0.1))
    ref = _KalmanBefore8(model, 5e-6, 1e-3, 0.1)
    rng = np.random.default_rng(3)
    pkts = packets_of(2000)
    for k in range(2000):
        if k >= 4 and rng.random() > 0.1:  # 40 ms, 10 % loss, in order
            twin.receive(pkts[k - 4])
            ref.receive(pkts[k - 4])
        assert twin.step(k) == ref.step(k)


# ---- the Kalman twin that never throws usable data away -------------------------------------------------
def batch_filter(ctx: TwinContext, packets: list[Packet]) -> np.ndarray:
    """The reference: a fresh filterpy filter over the packets sorted by k (first copy of a k wins), started as
    the twin starts (honest: at the earliest sample; oracle: the prior at sample 0), predict-only across gaps
    with the last input held; returns x (2,)."""
    twin = make_twin("kalman", ctx)  # only for its Q, R and start rule
    seen: dict[int, Packet] = {}
    for p in packets:
        seen.setdefault(p.k, p)
    # the twin's filter arithmetic (held against filterpy in tests/test_twins.py), so the folding compares exactly
    kf = Kalman2(Coeffs.of(ctx.model), twin.q, twin.r, np.zeros((2, 1)), np.eye(2))
    last, u = None, 0.0
    for k in sorted(seen):
        p = seen[k]
        if last is None:
            if ctx.oracle:  # the prior at sample 0, predicted to the first sample with u = 0
                kf.x, kf.P = np.array([[ctx.r0], [0.0]]), np.diag([ctx.noise.measurement_var, 1e-4])
                for _ in range(k):
                    kf.predict(u=np.array([[0.0 - ctx.model.u0]]))
                kf.update(np.array([[p.y]]))
            else:
                kf.x, kf.P = np.array([[p.y], [0.0]]), np.diag([twin.noise_fit.r, PRIOR_VELOCITY_VAR])
        else:
            for _ in range(k - last):
                kf.predict(u=np.array([[u - ctx.model.u0]]))
            kf.update(np.array([[p.y]]))
        last, u = k, p.u
    return kf.x[:, 0].copy()


def impaired_schedule(n: int, seed: int, loss: float = 0.1, max_delay: int = 20, dup: float = 0.05
                      ) -> dict[int, list[Packet]]:
    """Per tick, the packets delivered then: random loss, random delays (reordering), duplicates, shuffled."""
    rng = np.random.default_rng(seed)
    pkts = packets_of(n, seed)
    by_tick: dict[int, list[Packet]] = {}
    for p in pkts:
        if rng.random() < loss:
            continue
        for _ in range(2 if rng.random() < dup else 1):
            by_tick.setdefault(p.k + int(rng.integers(0, max_delay + 1)), []).append(p)
    for ps in by_tick.values():
        rng.shuffle(ps)
    return by_tick


@pytest.mark.parametrize("oracle", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_reordered_duplicated_and_lost_packets_give_the_batch_filter_exactly(seed, oracle):
    n = 400
    ctx = TwinContext.oracle_of(PAPER_MODEL, r0=0.2) if oracle else TwinContext(model=PAPER_MODEL)
    by_tick = impaired_schedule(n, seed)
    twin = make_twin("kalman", ctx)
    now = make_twin("kalman-nowcast", ctx)
    delivered: list[Packet] = []
    for k in range(n + 25):
        for p in by_tick.get(k, []):
            twin.receive(p)
            now.receive(p)
            delivered.append(p)
        y = twin.step(k)
        y_now = now.step(k)
        if delivered and (k % 37 == 0 or k == n + 24):
            x = batch_filter(ctx, delivered)
            assert np.array_equal(twin.kf.x[:, 0], x), k
            assert y == x[0]
            newest = max(p.k for p in delivered)
            assert twin.newest == newest
            xn = x.copy()
            for _ in range(k - newest):
                xn = advance(xn[0], xn[1], delivered_u(delivered, newest) - ctx.model.u0, now.m)
            assert y_now == pytest.approx(xn[0], rel=0, abs=1e-15)
    dups = sum(len(ps) for ps in by_tick.values()) - len({p.k for ps in by_tick.values() for p in ps})
    assert twin.rejected["duplicate"] == dups and sum(twin.rejected.values()) == dups
    assert twin.refiltered > 0  # reordering happened and was re-filtered


def delivered_u(packets: list[Packet], k: int) -> float:
    return next(p.u for p in packets if p.k == k)


@settings(max_examples=40, deadline=None)
@given(st.permutations(list(range(30))), st.lists(st.integers(0, 29), max_size=6), st.sets(st.integers(0, 29),
                                                                                             max_size=8))
def test_any_arrival_order_within_the_window_gives_the_batch_filter(order, dups, lost):
    """Hypothesis: any permutation of 30 samples (some lost, some duplicated), delivered one per tick into a
    window of 64, ends with the batch filter's estimate exactly."""
    pkts = packets_of(30, seed=5)
    seq = [pkts[k] for k in order if k not in lost] + [pkts[k] for k in dups if k not in lost]
    ctx = TwinContext(model=PAPER_MODEL)
    twin = make_twin("kalman", ctx)
    for i, p in enumerate(seq):
        twin.receive(p)
        twin.step(30 + i)
    if seq:
        assert np.array_equal(twin.kf.x[:, 0], batch_filter(ctx, seq))
    assert twin.rejected["duplicate"] == len(seq) - len({p.k for p in seq})


def test_a_packet_older_than_the_window_is_counted_and_dropped():
    ctx = TwinContext(model=PAPER_MODEL, settings=TwinConfig(window=8))
    twin = make_twin("kalman", ctx)
    pkts = packets_of(40)
    kept = [p for p in pkts[:21] if p.k not in (12, 13)]  # 12 and 13 late
    for k, p in enumerate(kept):
        twin.receive(p)
        twin.step(k)
    x = twin.kf.x.copy()
    twin.receive(pkts[12])  # newest accepted is 20: 12 <= 20 - 8 is outside the window
    twin.step(30)
    assert twin.rejected["too-old"] == 1 and np.array_equal(twin.kf.x, x)
    twin.receive(pkts[13])  # 13 > 12: still inside, re-filtered
    twin.step(31)
    assert twin.rejected["too-old"] == 1 and twin.refiltered == 7  # 14..20 folded again
    assert np.array_equal(twin.kf.x[:, 0], batch_filter(ctx, kept + [pkts[13]]))
    for k in range(21, 40):
        twin.receive(pkts[k])
        twin.step(32 + k)
    assert twin.newest == 39 and sum(twin.rejected.values()) == 1
    assert len(twin.packets) <= 17 and len(twin.posts) <= 17  # the ring: pruned to window + 1 at 2 window + 1


def test_the_window_keeps_a_start_point_across_a_long_gap():
    """A long loss before a late packet: the anchor (the newest posterior before the window) re-filters it."""
    ctx = TwinContext(model=PAPER_MODEL, settings=TwinConfig(window=16))
    twin = make_twin("kalman", ctx)
    pkts = packets_of(200)
    arrivals = {k: pkts[k] for k in range(10)} | {100: pkts[100], 101: pkts[101], 102: pkts[90]}
    seq = list(arrivals.values())  # 10..99 lost, except 90, which arrives after 101
    for k in range(103):
        if k in arrivals:
            twin.receive(arrivals[k])
        twin.step(k)
    assert np.array_equal(twin.kf.x[:, 0], batch_filter(ctx, seq))
    assert sum(twin.rejected.values()) == 0


# ---- what no twin accepts --------------------------------------------------------------------------------
GARBAGE = [
    (Packet(3, 0.03, 0.0, float("nan")), "non-finite"),
    (Packet(3, 0.03, float("inf"), 0.1), "non-finite"),
    (Packet(3, 0.03, 0.0, 2 * MAX_ABS), "out-of-range"),
    (Packet(3, 0.03, -2 * MAX_ABS, 0.1), "out-of-range"),
    (Packet(-1, 0.0, 0.0, 0.1), "negative-index"),
    (Packet(10**12, 1e10, 0.0, 0.1), "future"),
]


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_every_twin_counts_and_drops_garbage_and_stays_finite(arch):
    twin = make_twin(arch, TwinContext(model=PAPER_MODEL))
    good = packets_of(50)
    t0 = time.perf_counter()
    for k in range(50):
        twin.receive(good[k])
        if k == 5:
            for pkt, _ in GARBAGE:
                twin.receive(pkt)
            twin.receive(good[k])  # a duplicate
        assert math.isfinite(twin.step(k))
    assert time.perf_counter() - t0 < 5.0  # no 10^12-step loop
    expected = {}
    for _, reason in GARBAGE:
        expected[reason] = expected.get(reason, 0) + 1
    expected["duplicate"] = 1
    assert dict(twin.rejected) == expected
    assert twin.newest == 49


def test_a_packet_at_most_window_samples_ahead_of_the_twin_is_taken():
    """A plant clock slightly ahead of the cloud's is legitimate: k up to next tick + window."""
    twin = make_twin("kalman", TwinContext(model=PAPER_MODEL, settings=TwinConfig(window=10)))
    twin.step(0)
    twin.receive(Packet(11, 0.11, 0.0, 0.2))  # next tick 1, + 10
    twin.receive(Packet(12, 0.12, 0.0, 0.2))
    assert twin.rejected == {"future": 1}
    assert twin.step(1) == 0.2


@pytest.mark.parametrize("arch", ["controller-copy", "pid-tracking", "pid-feedforward"])
def test_hold_the_newest_twins_count_stale_and_duplicate_packets(arch):
    twin = make_twin(arch, TwinContext(model=PAPER_MODEL))
    for p in (Packet(5, 0.05, 0.0, 0.3), Packet(4, 0.04, 0.0, 0.1), Packet(5, 0.05, 0.0, 0.3)):
        twin.receive(p)
    assert twin.rejected == {"stale": 1, "duplicate": 1} and twin.newest == 5


def test_the_nowcast_across_a_long_outage_is_the_step_by_step_prediction():
    twin = make_twin("kalman-nowcast", TwinContext(model=PAPER_MODEL))
    twin.receive(Packet(0, 0.0, -0.3, 0.1))
    twin.step(0)
    x, u = twin.kf.x[:, 0].copy(), -0.3
    t0 = time.perf_counter()
    for k in range(1, 20001):  # 200 s of nothing: linear time, not quadratic
        y = twin.step(k)
        x = advance(x[0], x[1], u - twin.u0, twin.m)
        assert y == output(x[0], x[1], twin.m)
    assert time.perf_counter() - t0 < 10.0


# ---- III+ -------------------------------------------------------------------------------------------------
def test_the_feedforward_bandwidth_is_the_noise_optimum():
    assert feedforward_bandwidth(5e-6, 1e-3, Ts) == pytest.approx((5e-6 / (11 * 1e-3 * Ts**2)) ** 0.25)
    assert feedforward_bandwidth(5e-6, 1e-3, Ts) == pytest.approx(1.46, abs=0.01)
    honest = PidFeedforwardTwin(TwinContext(model=PAPER_MODEL))
    assert honest.w == pytest.approx(1.46, abs=0.01)  # the derived (q, r) of the exact model are the paper's
    assert PidFeedforwardTwin(TwinContext(model=PAPER_MODEL), w=2.0).w == 2.0
    assert feedforward_bandwidth(0.0, 1e-3, Ts) == 0.1 and feedforward_bandwidth(1.0, 1e-9, Ts) == 10.0


def _synthetic_run(twin, n: int, noise: float, seed: int = 0, delay: int = 4, loss: float = 0.0) -> float:
    """The exact model under steps and ramps of the gear command (accelerations up to 0.1 m/s^2); the twin
    tracks the delayed measurement; returns its mean |y' - y_true(k - delay)| after 5 s."""
    rng = np.random.default_rng(seed)
    A, B, C = PAPER_MODEL.physical()
    x, errs, queue = np.array([0.1, 0.0]), [], []
    for k in range(n):
        t = k * Ts
        u = -0.45 if t < 2 else (0.45 if t < 4 else 0.3 * math.sin(0.8 * t))  # steps then a smooth swing
        queue.append((Packet(k, t, u, float(C[0] @ x + noise * rng.standard_normal())), float(C[0] @ x)))
        if k >= delay:
            pkt, truth = queue[k - delay]
            if rng.random() >= loss:
                twin.receive(pkt)
        y = twin.step(k)
        if k >= delay and t >= 5.0:
            errs.append(abs(y - queue[k - delay][1]))
        x = A @ x + B[:, 0] * u
    return float(np.mean(errs))


def test_pid_feedforward_converges_and_beats_pid_tracking():
    ctx = TwinContext(model=PAPER_MODEL)
    # noise-free: the fed-forward model follows the plant exactly once the start is corrected
    ff = _synthetic_run(PidFeedforwardTwin(ctx), 2000, noise=0.0)
    iii = _synthetic_run(PidTrackingTwin(ctx), 2000, noise=0.0)
    assert ff < 1e-4 and iii > 10 * ff
    # with the paper's noise and loss, at their own tuning
    ff = np.mean([_synthetic_run(PidFeedforwardTwin(ctx), 3000, 0.0316, s, loss=0.025) for s in range(3)])
    iii = np.mean([_synthetic_run(PidTrackingTwin(ctx), 3000, 0.0316, s, loss=0.025) for s in range(3)])
    assert ff < 0.8 * iii


def test_pid_feedforward_holds_the_input_on_loss():
    twin = PidFeedforwardTwin(TwinContext(model=PAPER_MODEL))
    twin.receive(Packet(0, 0.0, -0.4, 0.5))
    twin.step(0)
    assert twin.u_ff == -0.4
    for k in range(1, 50):  # nothing arrives: the last input keeps accelerating the model (K < 0, u < 0)
        y = twin.step(k)
    assert y > 0.5 and twin.u_ff == -0.4


def test_the_cached_noise_fit_is_the_fit_and_a_twin_made_with_it_is_the_same(tmp_path, monkeypatch):
    """The twin service's (q, r) from the model cache: the same float64 numbers as the fit, a corrupt entry fitted
    afresh; a Kalman twin given the cache as its context's source gives the same outputs bit for bit."""
    from twinsync.studies.model_cache import cached_noise_fit, noise_fit_path

    monkeypatch.setenv("TWINSYNC_CACHE", str(tmp_path))
    model = innovations_model(3e-6, 2e-3, a=(-1.98, 0.985))
    fit = noise_from_model(model)
    assert not noise_fit_path(model).exists()
    assert cached_noise_fit(model) == fit  # a miss: fitted, stored
    assert noise_fit_path(model).is_file()
    assert cached_noise_fit(model) == fit  # a hit: read back exactly
    noise_fit_path(model).write_text("{not json")
    assert cached_noise_fit(model) == fit  # corrupt: fitted afresh
    assert noise_fit_path(innovations_model(5e-6, 1e-3)) != noise_fit_path(model)  # keyed by the model
    calls = []

    def counted(m):
        calls.append(m)
        return cached_noise_fit(m)

    packets = packets_of(300)
    plain = make_twin("kalman", TwinContext(model=model))
    cached = make_twin("kalman", TwinContext(model=model, noise_fits=counted))
    assert calls == [model] and cached.noise_fit == plain.noise_fit
    for k, pkt in enumerate(packets):
        plain.receive(pkt)
        cached.receive(pkt)
        assert plain.step(k) == cached.step(k)
