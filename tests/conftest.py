from __future__ import annotations

import os
import signal

import pytest

from tests.netns import pair  # noqa: F401 -- the fixture: two network namespaces joined by a veth pair
from tests.node import node_modules  # noqa: F401 -- the fixture: tests/interop's npm packages, installed
from twinsync.studies.identification import identify

# A suite started in the background of a non-interactive shell inherits SIGINT ignored, and so would every `up` it
# starts: the Ctrl-C tests would then test a process that may not hear Ctrl-C. A caught SIGINT here is reset to the
# default in each child at exec, as a terminal gives it.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session", autouse=True)
def model_cache(tmp_path_factory):
    """A model cache of the test session's own (commands and services started by tests inherit it)."""
    os.environ["TWINSYNC_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield


@pytest.fixture(scope="session")
def model_seed0():
    """The model identified on the default seed (one identification per test session)."""
    model, _ = identify()
    return model


@pytest.fixture(scope="session")
def model_file(tmp_path_factory, model_seed0):
    """That model as a file (for --model)."""
    path = tmp_path_factory.mktemp("model") / "model.json"
    model_seed0.save(path)
    return path
