"""netem-style link models (twinsync.link.netem): statistics in lockstep against sampling tolerances (binomial or
Markov-chain standard errors, 5 sigma), never timing; determinism; the paper model bit-identical with
FixedDelayBernoulli; validation and parsing."""

from __future__ import annotations

import math
import struct
from statistics import NormalDist

import numpy as np
import pytest

from tests.reference_links import FixedDelayBernoulli, make_impairment
from twinsync.link.netem import (
    PAYLOAD_BITS,
    PROFILE_DIR,
    Delivery,
    NetemError,
    NetemLink,
    NetemProfile,
    corrupt_values,
    expected_loss_rate,
    expected_mean_burst,
    load_profile,
    parse_assignments,
    parse_netem,
    profile_names,
    sample_crc,
)
from twinsync.seeds import rng_for

TS = 0.01  # 100 Hz, the paper's sample period
Z = 5.0  # tolerance in standard errors


def run(profile: NetemProfile, n: int, seed: int = 0) -> tuple[list[list[Delivery]], NetemLink]:
    """n packets at 100 Hz (t = k / 100, exact decimal times) through a fresh link."""
    link = NetemLink(profile, rng_for(seed, "link"))
    return [link.send(k, k / 100) for k in range(n)], link


def lost(fates) -> np.ndarray:
    return np.array([not f for f in fates])


def first_delays(fates) -> np.ndarray:
    return np.array([f[0].delay_s for f in fates if f])


def binomial_se(p: float, n: int) -> float:
    return math.sqrt(p * (1 - p) / n)


def markov_se(T: np.ndarray, f: np.ndarray, n: int, emission_var: np.ndarray | None = None) -> float:
    """Standard error of the mean of f(s_k) over n steps of the stationary chain T (asymptotic variance
    f'^T diag(pi) (2Z - I) f' with Z the fundamental matrix), plus independent emission noise per state."""
    m = len(T)
    w, v = np.linalg.eig(T.T)
    pi = np.real(v[:, np.argmin(abs(w - 1))])
    pi /= pi.sum()
    Zm = np.linalg.inv(np.eye(m) - T + np.outer(np.ones(m), pi))
    fc = f - pi @ f
    var = fc @ np.diag(pi) @ (2 * Zm - np.eye(m)) @ fc
    if emission_var is not None:
        var += pi @ emission_var
    return math.sqrt(var / n)


def bursts(mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True."""
    padded = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(padded)
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


# ---- the paper model, bit-identical ---------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_paper_profile_gives_exactly_the_fates_of_fixed_delay_bernoulli(seed):
    for profile in (NetemProfile(delay_s=0.040, loss=0.025), load_profile("paper")):
        link = NetemLink(profile, rng_for(seed, "link"))
        rng_old = rng_for(seed, "link")
        old = FixedDelayBernoulli(rng_old, 0.040, 0.025)
        for k in range(20_000):
            fate, new = old.fate(k), link.send(k, k * TS)
            assert fate.lost == (not new)
            if new:
                assert new == [Delivery(fate.delay_s, False, False)]
        # the generator passed in moved exactly as FixedDelayBernoulli moves it: one draw per packet
        assert link._rng.bit_generator.state == rng_old.bit_generator.state


def test_paper_profile_equals_the_registered_bernoulli_model_for_other_parameters():
    link = NetemLink(NetemProfile(delay_s=0.1, loss=0.3), rng_for(5, "link"))
    old = make_impairment("bernoulli", rng_for(5, "link"), delay_s=0.1, loss=0.3)
    assert all(old.fate(k).lost == (not link.send(k, k * TS)) for k in range(5_000))


# ---- loss models ------------------------------------------------------------------------------------------------
def test_random_loss_rate():
    n, p = 50_000, 0.1
    fates, link = run(NetemProfile(delay_s=0.04, loss=p), n)
    rate = lost(fates).mean()
    assert abs(rate - p) < Z * binomial_se(p, n)
    assert link.stats()["lost_random"] == lost(fates).sum()


def test_random_loss_correlation_makes_bursts_and_as_in_netem_lowers_the_rate():
    n, p = 50_000, 0.2
    plain = lost(run(NetemProfile(loss=p), n)[0])
    corr = lost(run(NetemProfile(loss=p, loss_correlation=0.5), n)[0])
    cond = corr[1:][corr[:-1]].mean()  # P(lost | previous lost)
    assert cond > 2 * corr.mean()
    assert abs(plain[1:][plain[:-1]].mean() - p) < Z * binomial_se(p, int(plain.sum()))
    assert corr.mean() < p - Z * binomial_se(p, n)  # get_crandom narrows the uniform (netem's known flaw)


def test_simple_gilbert_loss_rate_and_mean_burst_length():
    n, p, r = 100_000, 0.01, 0.25
    profile = NetemProfile(loss_model="gemodel", gemodel_p=p, gemodel_r=r)  # 1-h = 1, 1-k = 0
    fates, link = run(profile, n)
    mask = lost(fates)
    T = np.array([[1 - p, p], [r, 1 - r]])
    assert abs(mask.mean() - p / (p + r)) < Z * markov_se(T, np.array([0.0, 1.0]), n)
    runs = bursts(mask)
    sd = math.sqrt(1 - r) / r  # geometric burst lengths, mean 1/r
    assert abs(runs.mean() - 1 / r) < Z * sd / math.sqrt(len(runs))
    assert link.stats()["lost_burst"] == mask.sum() and link.stats()["lost_random"] == 0
    assert expected_loss_rate(profile) == pytest.approx(p / (p + r), rel=1e-12)
    assert expected_mean_burst(profile) == pytest.approx(1 / r, rel=1e-12)


def test_gilbert_elliott_stationary_loss():
    n, p, r, one_minus_h, one_minus_k = 100_000, 0.02, 0.2, 0.7, 0.01
    profile = NetemProfile(loss_model="gemodel", gemodel_p=p, gemodel_r=r, gemodel_one_minus_h=one_minus_h,
                           gemodel_one_minus_k=one_minus_k)
    fates, link = run(profile, n)
    expected = r / (p + r) * one_minus_k + p / (p + r) * one_minus_h  # pi_Good (1-k) + pi_Bad (1-h)
    e = np.array([one_minus_k, one_minus_h])
    se = markov_se(np.array([[1 - p, p], [r, 1 - r]]), e, n, emission_var=e * (1 - e))
    assert abs(lost(fates).mean() - expected) < Z * se
    s = link.stats()
    assert s["lost_random"] > 0 and s["lost_burst"] > 0  # losses in Good (1-k) and in Bad (1-h)
    assert expected_loss_rate(profile) == pytest.approx(expected, rel=1e-12)


def test_four_state_markov_stationary_loss_and_its_isolated_losses():
    n = 100_000
    p13, p31, p32, p23, p14 = 0.01, 0.3, 0.2, 0.4, 0.005
    profile = NetemProfile(loss_model="state", p13=p13, p31=p31, p32=p32, p23=p23, p14=p14)
    fates, link = run(profile, n)
    pi1 = 1 / (1 + p14 + p13 / p31 + p13 * p32 / (p31 * p23))  # balance equations of the 4-state chain
    pi3, pi4 = pi1 * p13 / p31, pi1 * p14
    T = np.array([[1 - p13 - p14, 0, p13, p14], [0, 1 - p23, p23, 0], [p31, p32, 1 - p31 - p32, 0], [1, 0, 0, 0]])
    assert abs(lost(fates).mean() - (pi3 + pi4)) < Z * markov_se(T, np.array([0.0, 0, 1, 1]), n)
    isolated = link.stats()["lost_random"]  # state 4
    assert abs(isolated / n - pi4) < Z * markov_se(T, np.array([0.0, 0, 0, 1]), n)
    assert expected_loss_rate(profile) == pytest.approx(pi3 + pi4, rel=1e-9)


# ---- delay and jitter -------------------------------------------------------------------------------------------
QS = (0.05, 0.5, 0.95)


def _cdf_matches(delays: np.ndarray, quantile, qs=QS) -> None:
    """The fraction of delays at or below the model's q-quantile is q, within binomial tolerance."""
    for q in qs:
        frac = (delays <= quantile(q)).mean()
        assert abs(frac - q) < Z * binomial_se(q, len(delays)), (q, frac)


def test_uniform_jitter_quantiles():
    mu, s = 0.050, 0.010
    d = first_delays(run(NetemProfile(delay_s=mu, jitter_s=s), 20_000)[0])
    _cdf_matches(d, lambda q: mu + s * (2 * q - 1))
    assert d.min() >= mu - s and d.max() < mu + s


def test_normal_jitter_quantiles():
    mu, s = 0.050, 0.010
    d = first_delays(run(NetemProfile(delay_s=mu, jitter_s=s, distribution="normal"), 20_000)[0])
    _cdf_matches(d, lambda q: mu + s * NormalDist().inv_cdf(q))
    assert abs(d.mean() - mu) < Z * s / math.sqrt(len(d))


def _pareto(q):  # netem's pareto.c table: Pareto(shape 3) centred on its mean 1.5, times 4/3, cut at 32767/8192
    return min(((1 - q) ** (-1 / 3) - 1.5) * 4 / 3, 32767 / 8192)


def test_pareto_jitter_follows_netems_table():
    mu, s = 0.100, 0.010
    d = first_delays(run(NetemProfile(delay_s=mu, jitter_s=s, distribution="pareto"), 20_000)[0])
    _cdf_matches(d, lambda q: mu + s * _pareto(q), qs=(0.05, 0.5, 0.9))
    assert d.min() >= mu - s * 2 / 3 and d.max() <= mu + s * 32767 / 8192
    assert np.median(d) < mu  # skewed: most packets a little early, a few very late


def test_paretonormal_jitter_is_a_quarter_normal_three_quarters_pareto():
    mu, s = 0.100, 0.010
    d = first_delays(run(NetemProfile(delay_s=mu, jitter_s=s, distribution="paretonormal"), 20_000)[0])
    _cdf_matches(d, lambda q: mu + s * (0.25 * NormalDist().inv_cdf(q) + 0.75 * _pareto(q)), qs=(0.05, 0.5, 0.9))


def test_delays_are_never_negative():
    mu, s = 0.005, 0.010
    d = first_delays(run(NetemProfile(delay_s=mu, jitter_s=s, distribution="normal"), 20_000)[0])
    assert d.min() == 0.0
    p0 = NormalDist().cdf(-mu / s)
    assert abs((d == 0).mean() - p0) < Z * binomial_se(p0, len(d))


def lag1(x: np.ndarray) -> float:
    return float(np.corrcoef(x[:-1], x[1:])[0, 1])


def test_delay_correlation_raises_the_lag1_autocorrelation():
    n = 20_000
    base = NetemProfile(delay_s=0.050, jitter_s=0.010)
    ac = {c: lag1(first_delays(run(base.replace(delay_correlation=c), n)[0])) for c in (0.0, 0.25, 0.5)}
    # netem's (1 - c) * fresh + c * last on the uniform is an AR(1) with coefficient c; the uniform map is linear
    for c, a in ac.items():
        assert abs(a - c) < Z * math.sqrt((1 - c * c) / n), ac
    assert ac[0.0] < ac[0.25] < ac[0.5]


# ---- duplicate, corrupt, reorder ------------------------------------------------------------------------------
def test_duplicate_and_corrupt_rates():
    n, dup, cor = 50_000, 0.05, 0.02
    fates, link = run(NetemProfile(delay_s=0.05, jitter_s=0.01, duplicate=dup, corrupt=cor), n)
    twice = np.array([len(f) == 2 for f in fates])
    assert abs(twice.mean() - dup) < Z * binomial_se(dup, n)
    assert all(not f[0].duplicate and (len(f) == 1 or f[1].duplicate) for f in fates)
    copies = [d for f in fates for d in f]
    corrupt = np.array([d.corrupt for d in copies])
    assert abs(corrupt.mean() - cor) < Z * binomial_se(cor, len(copies))
    s = link.stats()
    assert (s["duplicated"], s["corrupted"], s["delivered"]) == (twice.sum(), corrupt.sum(), len(copies))


def test_reorder_sends_a_fraction_at_once():
    n, p = 50_000, 0.1
    fates, link = run(NetemProfile(delay_s=0.05, reorder=p), n)
    d = first_delays(fates)
    assert abs((d == 0).mean() - p) < Z * binomial_se(p, n)
    assert set(np.unique(d)) == {0.0, 0.05} and link.stats()["reordered"] == (d == 0).sum()


def test_reorder_gap_every_gap_th_packet_and_the_gap_renewal_rate():
    fates, _ = run(NetemProfile(delay_s=0.05, reorder=1.0, reorder_gap=5), 100)
    assert [k for k, f in enumerate(fates) if f[0].delay_s == 0] == list(range(4, 100, 5))
    # "reorder 25% gap 5": 4 packets delayed, then each with probability 1/4 until one goes: 1 in 4 + 4 = 8
    n, p, gap = 50_000, 0.25, 5
    d = first_delays(run(NetemProfile(delay_s=0.05, reorder=p, reorder_gap=gap), n)[0])
    cycle_mean, cycle_sd = gap - 1 + 1 / p, math.sqrt(1 - p) / p
    se = cycle_sd / math.sqrt(n / cycle_mean) / cycle_mean**2
    assert abs((d == 0).mean() - 1 / cycle_mean) < Z * se


def overtaken_fraction(fates) -> float:
    """Fraction of the delivered packets that arrive after a later-sent one (receiver orders by due, k)."""
    arrivals = sorted((k / 100 + f[0].delay_s, k) for k, f in enumerate(fates) if f)
    top, late = -1, 0
    for _, k in arrivals:
        if k < top:
            late += 1
        top = max(top, k)
    return late / len(arrivals)


def test_jitter_reorders_as_the_model_predicts():
    n, spacing = 20_000, TS
    x = np.linspace(-1, 1, 40_001)[1:-1]  # jitter / sigma, uniform
    measured = {}
    for sigma in (0.0, 0.005, 0.010, 0.015, 0.020):
        fates, _ = run(NetemProfile(delay_s=0.050, jitter_s=sigma), n)
        measured[sigma] = overtaken_fraction(fates)
        if sigma == 0:
            assert measured[sigma] == 0
            continue
        # packet n with jitter X is overtaken by n + j if X_{n+j} < X - j * spacing; X uniform on [-sigma, sigma]
        survive = np.ones_like(x)
        for j in range(1, int(2 * sigma / spacing) + 2):
            survive *= 1 - np.clip((x * sigma - j * spacing + sigma) / (2 * sigma), 0, 1)
        expected = 1 - survive.mean()
        assert abs(measured[sigma] - expected) < Z * 2 * binomial_se(max(expected, 1e-3), n), (sigma, measured)
    values = list(measured.values())
    assert values == sorted(values) and values[-1] > 0.2


# ---- rate and queue -----------------------------------------------------------------------------------------------
def test_rate_limit_caps_throughput_keeps_order_and_drops_at_the_queue_limit():
    profile = load_profile("congested")  # 80 kbit/s for 96 kbit/s offered, 120 B packets, limit 50, 20 ms
    n = 3_000
    fates, link = run(profile, n)
    tx = 120 * 8 / 80_000
    departures = np.array([k / 100 + f[0].delay_s for k, f in enumerate(fates) if f])
    assert np.all(np.diff(departures) >= tx - 1e-9)  # serialised, in send order: throughput <= rate
    bits = len(departures) * 120 * 8
    assert bits / (departures[-1] - departures[0] + tx) <= 80_000 * (1 + 1e-9)
    s = link.stats()
    assert s["lost_queue"] > 0 and s["lost"] == s["lost_queue"]
    second_half = lost(fates)[n // 2:].mean()
    assert second_half == pytest.approx(1 - 80 / 96, abs=0.01)  # saturated: what exceeds the rate is dropped
    assert max(first_delays(fates)) == pytest.approx(0.02 + 50 * tx, abs=2 * tx)  # a full queue: limit x tx


def test_rate_above_the_load_only_adds_the_transmission_time():
    fates, link = run(NetemProfile(delay_s=0.02, rate_bps=200_000, packet_bytes=120), 2_000)
    assert link.stats()["lost"] == 0
    assert np.allclose(first_delays(fates), 0.02 + 120 * 8 / 200_000, rtol=0, atol=1e-12)


def test_rate_with_jitter_keeps_packets_in_order():
    fates, _ = run(NetemProfile(delay_s=0.05, jitter_s=0.02, rate_bps=1e6), 5_000)
    assert overtaken_fraction(fates) == 0


def test_limit_bounds_the_packets_in_flight_without_a_rate():
    link = NetemLink(NetemProfile(delay_s=1.0, limit=50), rng_for(0, "link"))
    for k in range(1_000):
        link.send(k, k / 100)
        assert len(link) <= 50
    assert link.stats()["lost_queue"] > 0


def test_packet_overhead_and_cells_set_the_transmission_time():
    p = NetemProfile(rate_bps=8_000, packet_bytes=100, packet_overhead=10, cell_size=48, cell_overhead=5)
    assert p.tx_time_s == pytest.approx(3 * 53 * 8 / 8_000)  # 110 B -> 3 cells of 48 + 5 B


# ---- outages and flapping -----------------------------------------------------------------------------------
def test_outage_loses_every_packet_in_the_window_and_none_outside():
    n = 3_000
    fates, link = run(NetemProfile(delay_s=0.04, outages=((20.0, 22.0),)), n)
    expected = np.array([2000 <= k < 2200 for k in range(n)])
    assert np.array_equal(lost(fates), expected)
    assert link.stats()["lost_outage"] == 200
    # the built-in profile: the paper's random losses outside the window, unchanged
    out, _ = run(load_profile("outage"), n, seed=3)
    paper, _ = run(load_profile("paper"), n, seed=3)
    assert np.array_equal(lost(out), lost(paper) | expected)


def test_flapping_is_down_for_d_every_p_from_t0():
    n = 3_000
    fates, link = run(NetemProfile(delay_s=0.04, flap_period_s=5.0, flap_down_s=0.5, flap_start_s=10.0), n)
    expected = np.array([k >= 1000 and (k - 1000) % 500 < 50 for k in range(n)])
    assert np.array_equal(lost(fates), expected)
    assert link.stats()["lost_outage"] == expected.sum() == 200


def test_window_boundaries_tolerate_rounding_of_sample_times():
    # sample times k * Ts (as the plant computes them) land a hair on either side of a boundary
    p = NetemProfile(outages=((20.3, 22.7),), flap_period_s=0.7, flap_down_s=0.1, flap_start_s=30.1)
    for k in range(0, 6_000):
        in_outage = 2030 <= k < 2270
        flapping = k >= 3010 and (k - 3010) % 70 < 10
        assert p.is_down(k * TS) == (in_outage or flapping), k
    assert p.is_down(20.3 - 1e-12) and not p.is_down(22.7 - 1e-12) and not p.is_down(20.3 - 1e-6)


# ---- determinism and stream independence ------------------------------------------------------------------------
RICH = NetemProfile(delay_s=0.03, jitter_s=0.01, delay_correlation=0.3, distribution="paretonormal",
                    loss_model="gemodel", gemodel_p=0.01, gemodel_r=0.3, gemodel_one_minus_h=0.8,
                    gemodel_one_minus_k=0.005, duplicate=0.02, corrupt=0.01, reorder=0.02, rate_bps=2e6, limit=200,
                    outages=((5.0, 6.0),), flap_period_s=3.0, flap_down_s=0.2)


def test_same_seed_same_fates_other_seed_other_fates():
    a, la = run(RICH, 10_000, seed=3)
    b, lb = run(RICH, 10_000, seed=3)
    c, _ = run(RICH, 10_000, seed=4)
    assert a == b and la.stats() == lb.stats()
    assert a != c and not np.array_equal(lost(a), lost(c))


def test_changing_one_mechanism_does_not_shift_the_other_streams():
    base = NetemProfile(delay_s=0.05, jitter_s=0.02, distribution="normal", loss=0.05)
    a, _ = run(base, 10_000, seed=2)
    b, _ = run(base.replace(duplicate=0.2, corrupt=0.3), 10_000, seed=2)
    assert np.array_equal(lost(a), lost(b))
    assert np.array_equal(first_delays(a), first_delays(b))
    c, _ = run(base.replace(jitter_s=0.0), 10_000, seed=2)  # the delay stream is not the loss stream
    assert np.array_equal(lost(a), lost(c))


def test_stats_add_up():
    fates, link = run(RICH, 20_000, seed=1)
    s = link.stats()
    assert s["sent"] == 20_000 and s["delivered"] == sum(map(len, fates))
    assert s["sent"] == s["lost"] + s["delivered"] - s["duplicated"]
    assert s["lost"] == sum(1 for f in fates if not f)
    link = NetemLink(RICH, rng_for(1, "link"))
    causes = {}
    for k in range(20_000):
        f = link.send(k, k / 100)
        assert (link.last_loss is None) == bool(f)
        causes[link.last_loss] = causes.get(link.last_loss, 0) + 1
    assert {c: causes.get(c, 0) for c in ("random", "burst", "outage", "queue")} == {
        c: s[f"lost_{c}"] for c in ("random", "burst", "outage", "queue")}
    assert all(s[key] > 0 for key in ("lost_random", "lost_burst", "lost_outage", "duplicated", "corrupted",
                                      "reordered"))


# ---- validation ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "field", "words"), [
    ({"delay_s": -0.01}, "delay_s", "must be >= 0"),
    ({"loss": 1.5}, "loss", "must be in [0, 1] (got 1.5"),
    ({"duplicate": -0.1}, "duplicate", "must be in [0, 1]"),
    ({"distribution": "gauss"}, "distribution", "unknown distribution 'gauss'"),
    ({"loss_model": "bursty"}, "loss_model", "unknown loss model"),
    ({"jitter_s": math.nan}, "jitter_s", "must be finite"),
    ({"delay_s": True}, "delay_s", "must be a number"),
    ({"limit": 0}, "limit", "must be >= 1"),
    ({"limit": 2.5}, "limit", "must be an integer"),
    ({"reorder": 0.1}, "reorder", "needs delay_s > 0"),
    ({"gemodel_p": 0.1}, "gemodel_p", "loss_model 'gemodel'"),
    ({"loss_model": "state", "p13": 0.1, "p31": 0.3, "p32": 0.1}, "p23", "must be > 0 when p32 > 0"),
    ({"loss_model": "state", "p13": 0.7, "p14": 0.5}, "p14", "p13 + p14 must be <= 1"),
    ({"flap_period_s": 1.0, "flap_down_s": 2.0}, "flap_down_s", "must be <= flap_period_s"),
    ({"flap_down_s": 1.0}, "flap_down_s", "needs flap_period_s > 0"),
    ({"outages": ((3.0, 2.0),)}, "outages", "0 <= t1 < t2"),
    ({"outages": "20-22"}, "outages", "list of [t1, t2] pairs"),
])
def test_invalid_profiles_are_refused_naming_the_field(kwargs, field, words):
    with pytest.raises(NetemError) as exc:
        NetemProfile(**kwargs)
    assert exc.value.field == field and str(exc.value).startswith(f"{field}: ") and words in str(exc.value)


def test_from_dict_refuses_unknown_fields_and_round_trips():
    with pytest.raises(NetemError, match=r"^dealy_s: unknown field"):
        NetemProfile.from_dict({"dealy_s": 0.1})
    with pytest.raises(NetemError, match=r"^dealy_s: unknown field"):
        NetemProfile().replace(dealy_s=0.1)
    assert NetemProfile.from_dict(RICH.to_dict()) == RICH
    assert NetemProfile(delay_s=1, limit=50.0) == NetemProfile(delay_s=1.0, limit=50)


# ---- profiles on disk -------------------------------------------------------------------------------------------
def test_built_in_profiles_load_round_trip_and_match_their_description():
    assert set(profile_names()) >= {"paper", "wifi-bursty", "cellular", "congested", "outage", "flapping"}
    for name in profile_names():
        p = load_profile(name)
        assert load_profile(PROFILE_DIR / f"{name}.toml") == p == NetemProfile.from_dict(p.to_dict())
        assert NetemProfile(**parse_netem(p.to_netem())) == p
    wifi = load_profile("wifi-bursty")
    assert expected_loss_rate(wifi) == pytest.approx(0.03, abs=0.002)
    assert expected_mean_burst(wifi) == pytest.approx(4.0)


def test_load_profile_by_path_and_errors(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('delay_s = 0.01\nloss = "2.5%"\n')
    with pytest.raises(NetemError, match=r"^loss: must be a number.*mine\.toml"):
        load_profile(f)
    f.write_text("delay_s = 0.01\nloss = 0.5\n")
    assert load_profile(str(f)) == NetemProfile(delay_s=0.01, loss=0.5)
    with pytest.raises(NetemError, match="unknown network profile 'nope'.*paper"):
        load_profile("nope")
    with pytest.raises(NetemError, match="not found"):
        load_profile(tmp_path / "missing.toml")


# ---- parsing ----------------------------------------------------------------------------------------------------
def test_parse_assignments_reads_netem_units():
    assert parse_assignments(["loss=0.1", "jitter=10ms", "delay=40ms", "rate=1mbit"]) == {
        "loss": 0.1, "jitter_s": 0.01, "delay_s": 0.04, "rate_bps": 1e6}
    d = parse_assignments(["loss=2.5%", "delay_s=0.04", "jitter=500us", "rate=1kbps", "limit=50", "gap=5",
                           "distribution=normal", "outages=20s-22s,30-31", "flap_period=5s", "packet_bytes=1k"])
    assert d == {"loss": 0.025, "delay_s": 0.04, "jitter_s": 0.0005, "rate_bps": 8000.0, "limit": 50,
                 "reorder_gap": 5, "distribution": "normal", "outages": ((20.0, 22.0), (30.0, 31.0)),
                 "flap_period_s": 5.0, "packet_bytes": 1024}
    assert parse_assignments(["rate=80kbit"])["rate_bps"] == 80_000 and parse_assignments(["rate=1kibit"]) == {
        "rate_bps": 1024.0}
    assert load_profile("paper").replace(**parse_assignments(["delay=40ms", "loss=2.5%"])) == load_profile("paper")


@pytest.mark.parametrize(("item", "field", "words"), [
    ("delay=40", "delay_s", "give a unit"),
    ("loss=abc", "loss", "cannot read 'abc'"),
    ("rate=3furlongs", "rate_bps", "unknown rate unit"),
    ("delay_s=40parsecs", "delay_s", "unknown time unit"),
    ("limit=2.5", "limit", "not a whole number"),
    ("foo=1", "foo", "unknown field"),
])
def test_parse_assignments_refuses_naming_the_field(item, field, words):
    with pytest.raises(NetemError) as exc:
        parse_assignments([item])
    assert exc.value.field == field and words in str(exc.value)


def test_parse_netem_reads_tc_syntax_with_netems_defaults():
    assert NetemProfile(**parse_netem("delay 50ms 20ms distribution paretonormal loss 1% reorder 0.5%")) == \
        load_profile("cellular")
    ge = parse_netem("delay 10ms loss gemodel 1%")
    assert (ge["gemodel_p"], ge["gemodel_r"], ge["gemodel_one_minus_h"], ge["gemodel_one_minus_k"]) == (
        0.01, 0.99, 1.0, 0.0)
    st = parse_netem(["loss", "state", "2", "30"])  # bare numbers are percentages, as tc reads them
    assert (st["p13"], st["p31"], st["p32"], st["p23"], st["p14"]) == (0.02, 0.3, 0.0, 0.0, 0.0)
    assert parse_netem("delay 100ms 10ms 25% rate 1mbit 20 limit 100 duplicate 1% 10% gap 3 reorder 5%") == {
        "delay_s": 0.1, "jitter_s": 0.01, "delay_correlation": 0.25, "rate_bps": 1e6, "packet_overhead": 20,
        "limit": 100, "duplicate": 0.01, "duplicate_correlation": 0.1, "reorder_gap": 3, "reorder": 0.05}
    with pytest.raises(NetemError, match="unsupported netem option 'slot'"):
        parse_netem("delay 10ms slot 1ms")
    with pytest.raises(NetemError, match="^delay_s: .*give a unit"):
        parse_netem("delay 10")


# ---- corruption: which bit, and the check that detects it ------------------------------------------------------
def test_corrupted_copies_name_a_payload_bit_and_the_crc_detects_every_flip():
    fates, _ = run(NetemProfile(delay_s=0.01, corrupt=0.2, duplicate=0.2), 20_000)
    copies = [d for f in fates for d in f]
    bits = np.array([d.corrupt_bit for d in copies if d.corrupt])
    assert all(d.corrupt_bit == -1 for d in copies if not d.corrupt)
    assert bits.min() >= 0 and bits.max() < PAYLOAD_BITS and len(np.unique(bits)) == PAYLOAD_BITS
    assert abs(bits.mean() - (PAYLOAD_BITS - 1) / 2) < Z * math.sqrt((PAYLOAD_BITS**2 - 1) / 12 / len(bits))
    for k, t, u, y in [(0, 0.0, 0.0, 0.0), (1234, 12.34, -0.1234, 1.0), (7, 0.07, 0.5, 1.9999), (9, 0.09, 3e-7, -2.5)]:
        crc = sample_crc(k, t, u, y)
        for bit in range(PAYLOAD_BITS):
            u2, y2 = corrupt_values(u, y, bit)
            assert math.isfinite(u2) and math.isfinite(y2)
            assert struct.pack("<dd", u2, y2) != struct.pack("<dd", u, y)  # (0.0 -> -0.0 differs in its bits)
            assert sample_crc(k, t, u2, y2) != crc, (u, y, bit)
            assert (u2 == u or bit < 64) and (y2 == y or bit >= 64)  # one value damaged, the other intact
