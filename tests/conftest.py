from __future__ import annotations

import pytest

from common.experiment import identify


@pytest.fixture(scope="session")
def model_seed0():
    """The model identified on the default seed (one identification per test session)."""
    model, _ = identify(0)
    return model
