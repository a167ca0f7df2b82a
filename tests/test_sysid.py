import json

import numpy as np
import pytest

from common.plant import BallBeamParams
from common.sysid import IdentifiedModel, fit_armax


def test_identification_recovers_the_acceleration_gain_within_5_percent(model_seed0):
    true = BallBeamParams().acceleration_gain
    assert abs(model_seed0.acceleration_gain / true - 1) < 0.05
    assert np.all(np.abs(model_seed0.poles - 1.0) < 0.01)  # a (near) double integrator


def test_pem_recovers_a_known_armax_system_on_synthetic_data():
    rng = np.random.default_rng(3)
    n = 20000
    a, b, c = (-1.5, 0.7), (0.5, 0.25), (-0.6, 0.1)
    u = rng.choice([-1.0, 1.0], n)
    e = rng.normal(0, 0.1, n)
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = -a[0] * y[k - 1] - a[1] * y[k - 2] + b[0] * u[k - 1] + b[1] * u[k - 2] + e[k] + c[0] * e[k - 1] \
            + c[1] * e[k - 2]
    m = fit_armax(u, y, 1.0)
    assert np.allclose(m.a, a, atol=0.02) and np.allclose(m.b, b, atol=0.02) and np.allclose(m.c, c, atol=0.03)
    assert m.noise_var == pytest.approx(0.01, rel=0.05)


def test_model_json_roundtrip_and_statespace(tmp_path, model_seed0):
    path = tmp_path / "model.json"
    model_seed0.save(path)
    loaded = IdentifiedModel.load(path)
    assert loaded == model_seed0
    ss = loaded.to_statespace()
    A, B, C = loaded.physical()
    assert np.allclose(ss.A, A) and np.allclose(ss.B, B) and ss.dt == loaded.Ts
    # the physical basis: y = first state
    assert np.allclose(C, [[1.0, 0.0]])


@pytest.mark.parametrize(
    "content, message",
    [("{not json", "not valid JSON"), ("[1, 2]", "JSON object"), (json.dumps({"format": "x"}), "not a twinsync model"),
     (json.dumps({"format": "twinsync-model/1", "Ts": 0.01}), "bad model field")],
)
def test_corrupt_model_files_are_rejected_with_a_reason(tmp_path, content, message):
    path = tmp_path / "m.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        IdentifiedModel.load(path)


def test_missing_model_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        IdentifiedModel.load(tmp_path / "nope.json")
