import numpy as np

from tests.reference_links import FixedDelayBernoulli, LockstepLink
from twinsync.config import RunConfig
from twinsync.link.impairment import Packet
from twinsync.seeds import rng_for
from twinsync.studies.experiment import run_experiment


def test_same_seed_gives_identical_arrays(model_seed0):
    a = run_experiment(RunConfig(seed=4), model_seed0)
    b = run_experiment(RunConfig(seed=4), model_seed0)
    c = run_experiment(RunConfig(seed=5), model_seed0)
    for arch in a.runs:
        assert np.array_equal(a.runs[arch].y_twin, b.runs[arch].y_twin)
        assert np.array_equal(a.runs[arch].lost, b.runs[arch].lost)
    assert np.array_equal(a.trace.y, b.trace.y) and not np.array_equal(a.trace.y, c.trace.y)


def test_the_papers_qualitative_result(model_seed0):
    res = run_experiment(RunConfig(seed=0), model_seed0).metrics
    i, ii, iii = (res[a]["mean_abs_error_true"] for a in ("controller-copy", "kalman", "pid-tracking"))
    assert i > 10 * ii and i > 10 * iii  # architecture I diverges
    assert ii < 0.02 and iii < 0.02


def test_the_link_delays_by_whole_samples_and_loses_at_the_configured_rate():
    link = LockstepLink(FixedDelayBernoulli(rng_for(0, "link"), delay_s=0.04, loss=0.25), Ts=0.01)
    arrivals = {}
    for k in range(4000):
        _, tick = link.send(Packet(k, k * 0.01, 0.0, 0.0))
        for p in link.deliver(k):
            arrivals[p.k] = k
    assert all(tick - k == 4 for k, tick in arrivals.items())
    assert abs(link.lost / link.sent - 0.25) < 0.03


def test_no_loss_and_no_delay_delivers_everything_at_once():
    link = LockstepLink(FixedDelayBernoulli(rng_for(0, "link"), delay_s=0.0, loss=0.0), Ts=0.01)
    for k in range(10):
        link.send(Packet(k, k * 0.01, 0.0, 0.0))
        assert [p.k for p in link.deliver(k)] == [k]
