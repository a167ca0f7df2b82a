"""The netem link wired into a run: the configuration (``[network] model = "netem"``, ``--net``, ``--net-set``),
the proxy node's copies (duplicates, corruption with the CRC) and the receivers coping; the services in lockstep
bit-identical to the in-process run on a bursty, jittery, duplicating, corrupting link."""

from __future__ import annotations

import numpy as np
import pytest

from tests.system import one_line_error, run_system, twinsync
from twinsync.config import ConfigError, RunConfig, load_config
from twinsync.link.impairment import Packet
from twinsync.link.netem import sample_crc, uplink_link
from twinsync.logs.run_log import load_run
from twinsync.nodes import LockstepClock, ProxyNode, TwinNode
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.studies.experiment import run_experiment, run_twin

SHORT = {"scenario.duration_s": 8.0}


def test_a_profile_fills_the_netem_table_and_round_trips():
    cfg = RunConfig().with_network_profile("wifi-bursty")
    assert cfg.network.model == "netem" and cfg.network.profile == "wifi-bursty"
    assert cfg.network.netem.loss_model == "gemodel" and cfg.network.netem.delay_s == 0.010
    assert RunConfig.from_toml(cfg.to_toml()) == cfg
    # a file names a profile and changes one field: the profile's values, then the file's
    over = RunConfig.from_dict({"network": {"profile": "wifi-bursty", "netem": {"duplicate": 0.2}}})
    assert over.network.netem.duplicate == 0.2 and over.network.netem.gemodel_r == cfg.network.netem.gemodel_r
    assert "netem" not in RunConfig().to_dict()["network"]  # a bernoulli link prints as before


@pytest.mark.parametrize("data, key", [
    ({"network": {"model": "netem", "netem": {"delay_s": -0.01}}}, "network.netem.delay_s"),
    ({"network": {"model": "netem", "netem": {"loss": 1.5}}}, "network.netem.loss"),
    ({"network": {"model": "netem", "netem": {"distribution": "cauchy"}}}, "network.netem.distribution"),
    ({"network": {"model": "netem", "netem": {"bogus": 1}}}, "network.netem.bogus"),
    ({"network": {"profile": "no-such-profile"}}, "network.profile"),
    ({"network": {"model": "smoke-signals"}}, "network.model"),
])
def test_a_bad_link_is_refused_naming_the_key(data, key):
    with pytest.raises(ConfigError) as err:
        RunConfig.from_dict(data)
    assert err.value.key == key


def test_the_paper_profile_is_the_bernoulli_run_bit_for_bit(model_seed0):
    cfg = RunConfig().with_overrides(SHORT)
    trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
    netem = cfg.with_network_profile("paper")
    for arch in ("kalman", "pid-tracking"):
        a, b = run_twin(cfg, model_seed0, trace, arch), run_twin(netem, model_seed0, trace, arch)
        assert np.array_equal(a.y_twin, b.y_twin) and np.array_equal(a.lost, b.lost)


def test_duplicates_and_corrupt_copies_never_reach_the_twin_twice_or_damaged():
    cfg = RunConfig().with_overrides(SHORT).with_network_profile("paper")
    cfg = cfg.with_overrides({"network.netem.duplicate": 0.2, "network.netem.corrupt": 0.1,
                              "network.netem.jitter_s": 0.02})

    class Recorder:
        name = "recorder"

        def __init__(self):
            self.got = []

        def receive(self, pkt):
            self.got.append(pkt)

        def step(self, k):
            return 0.0

    clock = LockstepClock(cfg.plant.Ts)
    proxy, rec = ProxyNode(uplink_link(cfg), clock), Recorder()
    node = TwinNode(rec, clock)
    node.start(cfg.n_samples)
    sent = {}
    dup = corrupt = 0
    for k in range(cfg.n_samples):
        pkt = Packet(k, k * cfg.plant.Ts, 0.01 * np.sin(k), 0.5 + 0.001 * k)
        sent[k] = pkt
        s = proxy.on_uplink(pkt, k)
        dup += s.duplicated
        corrupt += s.corrupted
        node.on_frame(k, proxy.release(k))
    assert dup > 100 and corrupt > 50  # the link did both, often
    assert node.corrupt > 0 and node.corrupt <= corrupt  # copies still in flight at the end never arrived
    assert all(p == sent[p.k] for p in rec.got)  # nothing damaged reached the twin
    assert len(rec.got) - len({p.k for p in rec.got}) > 0  # duplicates do reach it: the twins refuse them (gate)


def test_crc_detects_every_single_bit_flip_of_the_payload():
    from twinsync.link.netem import PAYLOAD_BITS, corrupt_values

    k, t, u, y = 123, 1.23, 0.0123, 0.777
    crc = sample_crc(k, t, u, y)
    for bit in range(PAYLOAD_BITS):
        u2, y2 = corrupt_values(u, y, bit)
        assert (u2, y2) != (u, y) and sample_crc(k, t, u2, y2) != crc
    assert sample_crc(-1, t, u, y) == sample_crc(2**64 - 1, t, u, y)  # any int k, modulo 2^64: never raises
    sample_crc(10**30, t, u, y)


@pytest.mark.parametrize("argv, needle", [
    (["--net", "no-such-profile"], "unknown network profile"),
    (["--net-set", "loss=150%"], "loss"),
    (["--net-set", "bogus=1"], "bogus"),
    (["--net", "wifi-bursty", "--set", "network.netem.distribution=cauchy"], "network.netem.distribution"),
    (["--net", "wifi-bursty", "--delay", "-0.01"], "network.netem.delay_s"),
])
def test_bad_links_on_the_command_line_exit_2_with_one_line(argv, needle):
    one_line_error(twinsync("experiment", *argv, "--no-plots"), needle)


def test_the_net_flag_reaches_the_run():
    r = twinsync("config", "show", "--net", "cellular", "--net-set", "loss=1% jitter=5ms")
    assert r.returncode == 0, r.stderr
    cfg = RunConfig.from_toml(r.stdout)
    assert cfg.network.profile == "cellular" and cfg.network.netem.loss == 0.01 and cfg.network.netem.jitter_s == 0.005


def test_lockstep_services_on_a_netem_link_equal_the_in_process_run(tmp_path, model_file, model_seed0):
    cfg = load_config(None, SHORT).with_network_profile("wifi-bursty").with_overrides(
        {"clock": "lockstep", "seed": 4, "twin.arch": "kalman-nowcast", "network.netem.duplicate": 0.05,
         "network.netem.corrupt": 0.05, "network.netem.jitter_s": 0.01})
    codes, _, log, _ = run_system(tmp_path, model_file, config=cfg)
    assert set(codes.values()) == {0}, codes
    ref = run_experiment(cfg, model_seed0, ("kalman-nowcast",))
    run = load_run(log)
    assert np.array_equal(run.y_twin, ref.runs["kalman-nowcast"].y_twin)
    links = [o for _, _, o in run.log.messages("/link")]
    assert sum(o["copies"] == 2 for o in links) > 0 and sum(o["corrupted"] for o in links) > 0
    assert {o["cause"] for o in links if o["lost"]} <= {"random", "burst", "outage", "queue"}
