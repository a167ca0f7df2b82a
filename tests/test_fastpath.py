"""twinsync.fastpath: which fast path covers a configuration, and why not."""

from dataclasses import replace

import pytest

from twinsync.config import RunConfig
from twinsync.fastpath import fast_paths, online_needs
from twinsync.link.netem import NetemProfile
from twinsync.twins.names import ARCHITECTURES

PD = {"controller.structure": "pd-filtered", "controller.ki": 0.0, "controller.filter_tau": 0.05}


def netem(**fields) -> RunConfig:
    cfg = RunConfig()
    return replace(cfg, network=replace(cfg.network, model="netem", netem=NetemProfile(**fields)))


def test_the_paper_configuration_has_every_fast_path():
    fp = fast_paths(RunConfig())
    assert (fp.plant, fp.link, fp.batch_twin, fp.online_twin) == (None, None, None, None)


@pytest.mark.parametrize("over, why", [
    ({"plant.servo_tau": 0.02}, "a servo lag (plant.servo_tau)"),
    ({"scenario.dither": 0.1}, "a dither"),
    (PD, "the pd-filtered controller"),
])
def test_the_batch_plant(over, why):
    assert fast_paths(RunConfig().with_overrides(over)).plant == why
    faulty = RunConfig.from_dict({"faults": [{"kind": "mass", "t_s": 10.0, "value": 1.2}]})
    assert fast_paths(faulty).plant == "plant faults"


@pytest.mark.parametrize("cfg, why", [
    (netem(jitter_s=0.005), "a link with jitter"),
    (netem(duplicate=0.1), "a link with duplication"),
    (netem(loss_model="gemodel", gemodel_p=0.05, gemodel_r=0.3), "a link with gemodel loss"),
    (netem(rate_bps=1e5), "a link with a rate"),
    (netem(delay_s=0.04, limit=5), "a link with more packets in flight than its limit"),
    (RunConfig().with_overrides({"network.delay_s": 20.0}), "a link with more packets in flight than its limit"),
    (netem(delay_s=0.02, loss=0.1), None),
    (RunConfig().with_overrides({"network.loss": 0.3, "network.delay_s": 0.0}), None),
])
def test_the_link_drawn_at_once(cfg, why):
    assert fast_paths(cfg).link == why


def test_a_fleet_needs_one_delay_one_architecture_and_honest_twins():
    a, b = RunConfig(), RunConfig().with_overrides({"network.delay_s": 0.05})
    assert fast_paths([a, a]).link is None and fast_paths([a, b]).link == "links of different delays"
    assert fast_paths([a, b]).online_twin == "links of different delays"
    c = RunConfig().with_overrides({"twin.arch": "kalman-nowcast"})
    assert fast_paths([a, c]).online_twin == "more than one architecture"
    assert fast_paths(c).online_twin == "kalman-nowcast has no online form"
    assert fast_paths(RunConfig().with_overrides({"twin.knowledge": "oracle"})).online_twin == "oracle knowledge"
    assert online_needs() == "honest kalman twins on fixed-delay, random-loss links with one delay"


def test_the_batch_twins_are_the_registered_ones():
    pd = RunConfig().with_overrides(PD)
    for name, a in ARCHITECTURES.items():
        assert (fast_paths(RunConfig(), name).batch_twin is None) == a.batch
        assert (fast_paths(pd, name).batch_twin is None) == (a.batch and not a.copies_controller)
    assert fast_paths(RunConfig(), "ukf").batch_twin == "ukf has no batch form"
    assert fast_paths(pd, "I").batch_twin == ("controller-copy copies the pd-filtered controller (the batch copies pid "
                                             "only)")
