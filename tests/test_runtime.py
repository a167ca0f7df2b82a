"""The services' signal handling: a SIGTERM never cuts a critical section (an MCAP chunk being closed)."""

import os
import signal

import pytest

from twinsync.services.runtime import Interrupts, Shutdown


@pytest.fixture()
def interrupts():
    old = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    it = Interrupts()
    it.install()
    yield it
    signal.signal(signal.SIGTERM, old[0])
    signal.signal(signal.SIGINT, old[1])


def test_a_signal_outside_a_critical_section_raises_at_once(interrupts):
    with pytest.raises(Shutdown, match="SIGTERM"):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler runs at the next bytecode boundary
            pass


def test_a_signal_inside_a_critical_section_waits_for_its_end(interrupts):
    done = []
    with pytest.raises(Shutdown, match="SIGINT"):
        with interrupts.critical():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
            with interrupts.critical():  # nested sections too
                done.append("inner")
            done.append("outer")  # still runs: the signal is pending
    assert done == ["inner", "outer"]


def test_after_the_first_signal_further_ones_are_ignored(interrupts):
    with pytest.raises(Shutdown):
        with interrupts.critical():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
            os.kill(os.getpid(), signal.SIGTERM)  # ignored now: does not kill the test process
            for _ in range(1000):
                pass
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
