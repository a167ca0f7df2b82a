"""The vectorised in-process core (twinsync.batch) against the scalar one: every run of a batch equals the same
run alone, bit for bit (y', the alarm, the health test) and metric for metric (==)."""

from dataclasses import replace

import numpy as np
import pytest

from twinsync.config import RunConfig
from twinsync.link.netem import NetemProfile
from twinsync.link.schedule import schedule
from twinsync.plant.batch import simulate_batch
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.studies.experiment import run_experiment
from twinsync.studies.montecarlo import BatchStats, run_experiments
from twinsync.twins.names import ARCHITECTURES

BATCH_ARCHS = tuple(a.name for a in ARCHITECTURES.values() if a.batch)  # the architectures the batch twins have

SHORT = {"scenario.duration_s": 4.0}  # 400 samples: every mechanism (start, losses, the 1 s health window) acts


def short(seed: int, **over) -> RunConfig:
    return RunConfig(seed=seed).with_overrides({**SHORT, **over})


def netem(cfg: RunConfig, profile: NetemProfile) -> RunConfig:
    return replace(cfg, network=replace(cfg.network, model="netem", netem=profile))


def test_the_batch_plant_is_the_scalar_plant():
    cfgs = [short(s) for s in (0, 1, 7)]
    for cfg, got in zip(cfgs, simulate_batch(cfgs, min_batch=1), strict=True):
        ref = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
        for f in ("t", "u", "y", "r", "rdot", "setpoint", "saturated", "off_beam"):
            assert np.array_equal(getattr(got, f), getattr(ref, f)), f
        assert got.beam == ref.beam


@pytest.mark.parametrize("over", [{}, {"network.delay_s": 0.0, "network.loss": 0.3},
                                  {"network.delay_s": 0.013, "network.loss": 0.6}])
def test_the_paper_links_uniforms_drawn_at_once_are_the_scalar_links(over):
    cfg = short(3, **over)
    t = np.arange(cfg.n_samples) * cfg.plant.Ts
    fast, slow = schedule(cfg, t), schedule(cfg, t, fast=False)
    assert fast.in_order and slow.in_order
    for f in ("lost", "k", "due"):
        assert np.array_equal(getattr(fast, f), getattr(slow, f)), f


def test_every_run_of_a_batch_equals_the_run_alone(model_seed0):
    other = replace(model_seed0, b=tuple(1.05 * v for v in model_seed0.b), u0=model_seed0.u0 + 0.001)
    bursty = NetemProfile(delay_s=0.03, loss_model="gemodel", gemodel_p=0.05, gemodel_r=0.3)
    dup = NetemProfile(delay_s=0.02, jitter_s=0.02, duplicate=0.2)
    points = [(short(0), model_seed0), (short(1), other), (short(0, **{"network.delay_s": 0.0,
                                                                        "network.loss": 0.3}), model_seed0),
              (short(2, **{"network.delay_s": 0.9, "network.loss": 0.5}), other),  # beyond the outputs kept
              (short(1, **{"twin.knowledge": "oracle"}), model_seed0), (netem(short(4), bursty), other),
              (netem(short(5), dup), model_seed0)]  # duplicates and reordering: the scalar core
    cfgs, models = [p[0] for p in points], [p[1] for p in points]
    archs = BATCH_ARCHS  # every architecture the batch covers (ukf runs the scalar core: not compared here)
    stats = BatchStats()
    got = run_experiments(cfgs, models, archs, stats, min_group=1, min_plants=1)
    assert not schedule(cfgs[-1], got[-1].trace.t).in_order
    assert stats.vectorised == 6 * 5 and stats.scalar == 5  # the last point's runs: the scalar core
    for cfg, model, res in zip(cfgs, models, got, strict=True):
        ref = run_experiment(cfg, model, archs)
        assert list(res.runs) == list(ref.runs)
        for arch, run in ref.runs.items():
            b = res.runs[arch]
            assert np.array_equal(b.y_twin, run.y_twin), arch
            assert np.array_equal(b.alarm, run.alarm) and np.array_equal(b.lost, run.lost), arch
            assert np.array_equal(b.health, run.health, equal_nan=True), arch
            assert np.array_equal(b.sync_est, run.sync_est, equal_nan=True), arch
            assert res.metrics[arch] == ref.metrics[arch], arch
