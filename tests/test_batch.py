"""The Monte Carlo (twinsync.studies.montecarlo) against the scalar experiment: every run of a batch equals the same
run alone, bit for bit (y', the alarm, the health test, the fault detector) and metric for metric (==). Each batched
form against its scalar form (the plant, the link's schedule, the twins, the monitor): tests/test_forms.py."""

from dataclasses import replace

import numpy as np

from twinsync.config import RunConfig
from twinsync.link.netem import NetemProfile
from twinsync.link.schedule import schedule
from twinsync.studies.experiment import run_experiment
from twinsync.studies.montecarlo import BatchStats, run_experiments
from twinsync.twins.names import ARCHITECTURES

BATCH_ARCHS = tuple(a.name for a in ARCHITECTURES.values() if a.batch)  # the architectures the batch twins have

SHORT = {"scenario.duration_s": 4.0}  # 400 samples: every mechanism (start, losses, the 1 s health window) acts


def short(seed: int, **over) -> RunConfig:
    return RunConfig(seed=seed).with_overrides({**SHORT, **over})


def netem(cfg: RunConfig, profile: NetemProfile) -> RunConfig:
    return replace(cfg, network=replace(cfg.network, model="netem", netem=profile))


def test_every_run_of_a_batch_equals_the_run_alone(model_seed0):
    other = replace(model_seed0, b=tuple(1.05 * v for v in model_seed0.b), u0=model_seed0.u0 + 0.001)
    bursty = NetemProfile(delay_s=0.03, loss_model="gemodel", gemodel_p=0.05, gemodel_r=0.3)
    dup = NetemProfile(delay_s=0.02, jitter_s=0.02, duplicate=0.2)
    points = [(short(0), model_seed0), (short(1), other), (short(0, **{"network.delay_s": 0.0,
                                                                        "network.loss": 0.3}), model_seed0),
              (short(2, **{"network.delay_s": 0.9, "network.loss": 0.5}), other),  # beyond the outputs kept
              (short(1, **{"twin.knowledge": "oracle"}), model_seed0), (netem(short(4), bursty), other),
              (short(3, faults=[{"kind": "sensor-bias", "t_s": 2.0, "value": 0.3}]), model_seed0),  # detected
              (netem(short(5), dup), model_seed0)]  # duplicates and reordering: the scalar core
    cfgs, models = [p[0] for p in points], [p[1] for p in points]
    archs = BATCH_ARCHS  # every architecture the batch covers (ukf runs the scalar core: not compared here)
    stats = BatchStats()
    got = run_experiments(cfgs, models, archs, stats, min_group=1, min_plants=1)
    assert not schedule(cfgs[-1], got[-1].trace.t).in_order
    assert stats.vectorised == 7 * 5 and stats.scalar == 5  # the last point's runs: the scalar core
    for cfg, model, res in zip(cfgs, models, got, strict=True):
        ref = run_experiment(cfg, model, archs)
        assert list(res.runs) == list(ref.runs)
        for arch, run in ref.runs.items():
            b = res.runs[arch]
            assert np.array_equal(b.y_twin, run.y_twin), arch
            assert np.array_equal(b.alarm, run.alarm) and np.array_equal(b.lost, run.lost), arch
            assert np.array_equal(b.fault, run.fault), arch
            assert np.array_equal(b.health, run.health, equal_nan=True), arch
            assert np.array_equal(b.sync_est, run.sync_est, equal_nan=True), arch
            assert res.metrics[arch] == ref.metrics[arch], arch
    assert got[-2].runs["kalman"].fault.any() and not got[0].runs["kalman"].fault.any()
