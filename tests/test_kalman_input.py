"""Issue 22, item 4: ``kalman-input-nowcast``, the Kalman twin whose predictions across gaps and the delay are
driven by a copy of the local controller on its own estimate instead of the last received input."""

import numpy as np
import pytest

from twinsync.config import RunConfig
from twinsync.link.impairment import Packet
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.twins import TwinContext, make_twin


def trace_of(seed: int, duration_s: float = 50.0):
    cfg = RunConfig(seed=seed).with_overrides({"scenario.duration_s": duration_s})
    return cfg, simulate(LocalLoop.of_run(cfg), cfg.n_samples)


def packet(tr, k: int) -> Packet:
    return Packet(k, float(tr.t[k]), float(tr.u[k]), float(tr.y[k]))


def test_with_every_packet_on_time_the_copy_is_in_step_and_the_twin_is_the_nowcast(model_seed0):
    """Nothing to predict: the copy, stepped on the received y, gives the plant's own commands (offset 0 at
    every sample), and the output is kalman-nowcast's bit for bit."""
    cfg, tr = trace_of(1, 10.0)
    ctx = TwinContext.of_run(cfg, model_seed0)
    twin, now = make_twin("kalman-input-nowcast", ctx), make_twin("kalman-nowcast", ctx)
    for k in range(cfg.n_samples):
        twin.receive(packet(tr, k))
        now.receive(packet(tr, k))
        assert twin.step(k) == now.step(k), k
        assert twin._offset == 0.0, k


def test_across_long_gaps_the_copy_predicts_the_plant_better_than_a_held_input(model_seed0):
    """Gaps of 1.5 s at 40 places over two seeds the twins never saw (the model is seed 0's): the copy's commands
    are nearer the plant's than the held input, and the predicted position nearer the truth."""
    gap = 150
    err = {"kalman-nowcast": [], "kalman-input-nowcast": []}
    u_err = {"held": [], "copy": []}
    for seed in (1, 2):
        cfg, tr = trace_of(seed)
        ctx = TwinContext.of_run(cfg, model_seed0)
        for start in range(600, cfg.n_samples - gap, 215):
            for arch in err:
                twin = make_twin(arch, ctx)
                for k in range(start + 1):
                    twin.receive(packet(tr, k))
                    twin.step(k)
                ks = range(start + 1, start + gap + 1)
                ys, us = [], []
                for k in ks:
                    ys.append(twin.step(k))
                    if arch == "kalman-input-nowcast":
                        us.append(twin._cast[4])  # its command after sample k
                err[arch].append(np.mean(np.abs(np.array(ys) - tr.r[ks.start:ks.stop])))
                if us:
                    true_u = tr.u[ks.start:ks.stop]
                    u_err["copy"].append(np.mean(np.abs(np.array(us) - true_u)))
                    u_err["held"].append(np.mean(np.abs(tr.u[start] - true_u)))
    assert len(err["kalman-nowcast"]) >= 40
    assert np.mean(u_err["copy"]) < 0.9 * np.mean(u_err["held"]), u_err
    assert np.mean(err["kalman-input-nowcast"]) < 0.9 * np.mean(err["kalman-nowcast"]), err


@pytest.mark.parametrize("seed", range(4))
def test_late_and_lost_packets_give_the_in_order_fold_exactly(model_seed0, seed):
    """Packets delivered out of order (within the window) and with losses end where the same packets delivered in
    order end: the copy's state and offset are rewound and replayed with the filter."""
    cfg, tr = trace_of(3, 8.0)
    ctx = TwinContext.of_run(cfg, model_seed0)
    rng = np.random.default_rng(seed)
    kept = [k for k in range(cfg.n_samples) if rng.random() > 0.15]
    kept_set = set(kept)
    by_tick: dict[int, list[int]] = {}
    for k in kept:
        by_tick.setdefault(k + int(rng.integers(0, 12)), []).append(k)
    late, ordered = make_twin("kalman-input-nowcast", ctx), make_twin("kalman-input-nowcast", ctx)
    end = cfg.n_samples + 12
    for t in range(end):
        for k in rng.permutation(by_tick.get(t, [])):
            late.receive(packet(tr, int(k)))
        late.step(t)
    for t in range(end):
        if t in kept_set:
            ordered.receive(packet(tr, t))
        ordered.step(t)
    assert late.refiltered > 0
    assert late.kf.s == ordered.kf.s and late._offset == ordered._offset
    assert late.step(end) == ordered.step(end)
