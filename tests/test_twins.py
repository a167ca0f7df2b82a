import numpy as np
import pytest

from twinsync.link.impairment import Packet
from twinsync.plant.scenario import PAPER
from twinsync.sysid.model import IdentifiedModel
from twinsync.twins import ARCHITECTURES, SetpointSchedule, TwinContext, make_twin, resolve

# an exact ZOH double integrator with K = -0.21, Ts = 0.01: b1 = b2 = K Ts^2 / 2
DI = IdentifiedModel(Ts=0.01, a=(-2.0, 1.0), b=(-0.21e-4 / 2, -0.21e-4 / 2), c=(-1.9, 0.9), noise_var=1e-3)


def test_registry_accepts_names_and_the_papers_numerals():
    assert resolve("I") == "controller-copy" and resolve("ii") == "kalman" and resolve("III") == "pid-tracking"
    assert resolve("III+") == "pid-feedforward" and resolve("iii+") == "pid-feedforward"
    assert {"controller-copy", "kalman", "pid-tracking", "pid-feedforward"} <= set(ARCHITECTURES)
    with pytest.raises(ValueError, match="unknown architecture 'foo'"):
        resolve("foo")


def test_physical_basis_of_a_double_integrator():
    A, B, C = DI.physical()
    assert np.allclose(A, [[1, 0.01], [0, 1]])
    assert np.allclose(B[:, 0], [-0.21e-4 / 2, -0.21e-2])
    assert DI.acceleration_gain == pytest.approx(-0.21)


def test_kalman_twin_matches_a_hand_computed_step():
    """Oracle knowledge: the paper's Q, R and the prior P0 = diag(1e-3, 1e-4) at r0 = 0 (as before issue 8)."""
    ctx = TwinContext.oracle_of(DI, r0=PAPER.r0)
    twin = make_twin("kalman", ctx)
    A, B, C = DI.physical()
    Q, R = np.diag([0, 5e-6]), 1e-3
    x, P = np.array([0.0, 0.0]), np.diag([1e-3, 1e-4])
    # first packet (k = 0): update only (the initial state is at k = 0)
    twin.receive(Packet(0, 0.0, 0.3, 0.05))
    twin.step(0)
    S = C @ P @ C.T + R
    K = P @ C.T / S
    x = x + (K * (0.05 - C @ x))[:, 0]
    P = (np.eye(2) - K @ C) @ P
    # second packet: paper eqs. (2)-(6) by hand
    twin.receive(Packet(1, 0.01, -0.2, 0.02))
    y1 = twin.step(1)
    x = A @ x + B[:, 0] * 0.3
    P = A @ P @ A.T + Q
    S = C @ P @ C.T + R
    K = P @ C.T / S
    x = x + (K * (0.02 - C @ x))[:, 0]
    P = (np.eye(2) - K @ C) @ P
    assert np.allclose(twin.kf.x[:, 0], x, rtol=1e-12, atol=1e-15)
    assert np.allclose(twin.kf.P, P, rtol=1e-12)
    assert y1 == pytest.approx(float((C @ x)[0]))


def test_kalman_bridges_a_lost_packet_predict_only():
    ctx = TwinContext.oracle_of(DI)
    a, b = make_twin("kalman", ctx), make_twin("kalman", ctx)
    for tw in (a, b):
        tw.receive(Packet(0, 0.0, 0.3, 0.05))
        tw.step(0)
    a.receive(Packet(2, 0.02, 0.1, 0.04))  # packet 1 lost
    a.step(2)
    b.kf.predict(u=np.array([[0.3]]))  # gap: hold u_0
    b.kf.predict(u=np.array([[0.3]]))
    b.kf.update(np.array([[0.04]]))
    assert np.allclose(a.kf.x, b.kf.x)


def test_the_written_out_kalman_filter_agrees_with_filterpy():
    """twinsync.twins.linear2 (the Kalman twin's arithmetic, on floats and on batches) against filterpy's
    KalmanFilter over 500 predicts and updates: the same filter up to rounding (the sums are written out, not
    BLAS's), relative 1e-12."""
    from filterpy.kalman import KalmanFilter

    from twinsync.twins.linear2 import Coeffs, Kalman2

    A, B, C = DI.physical()
    x0, P0 = np.array([[0.1], [0.0]]), np.diag([1e-3, 1.0])
    ref = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    ref.F, ref.B, ref.H, ref.Q, ref.R = A, B, C, np.diag([0.0, 5e-6]), np.array([[1e-3]])
    ref.x, ref.P = x0.copy(), P0.copy()
    kf = Kalman2(Coeffs.of(DI), 5e-6, 1e-3, x0, P0)
    rng = np.random.default_rng(0)
    for _ in range(500):
        u, z = rng.normal(0.0, 0.3), rng.normal(0.1, 0.03)
        for f in (ref, kf):
            f.predict(u=np.array([[u]]))
            f.update(np.array([[z]]))
        assert np.allclose(kf.x, ref.x, rtol=1e-12, atol=1e-15) and np.allclose(kf.P, ref.P, rtol=1e-12)


def test_nowcast_predicts_to_now():
    ctx = TwinContext(model=DI)
    plain, now = make_twin("kalman", ctx), make_twin("kalman-nowcast", ctx)
    for tw in (plain, now):
        tw.receive(Packet(0, 0.0, -0.5, 0.0))
    assert now.step(0) == pytest.approx(plain.step(0))
    # four samples later with nothing new: the nowcast extrapolates with u held, the paper's observer holds
    assert plain.step(4) == pytest.approx(plain.step(0))
    assert now.step(4) > plain.step(4)  # -0.5 rad accelerates the ball towards +r


def test_pid_tracking_converges_to_a_constant_reference():
    ctx = TwinContext(model=DI)
    twin = make_twin("pid-tracking", ctx)
    twin.receive(Packet(0, 0.0, 0.0, 0.7))
    ys = [twin.step(k) for k in range(1500)]
    assert ys[-1] == pytest.approx(0.7, abs=1e-3)


def test_controller_copy_with_a_perfect_model_and_no_noise_copies_the_plant_input():
    ctx = TwinContext(model=DI, setpoints=SetpointSchedule.of(PAPER))
    twin = make_twin("controller-copy", ctx)
    from twinsync.plant.controller import make_controller

    pid = make_controller(ctx.controller, ctx.controller_plant)
    twin.receive(Packet(0, 0.0, 0.0, 0.2))
    twin.step(0)
    u_ref = pid.step(PAPER.setpoint(0.0), 0.2)
    assert twin.pid.integral == pytest.approx(pid.integral)
    assert np.isfinite(u_ref)
