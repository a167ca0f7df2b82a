"""The body of a run's ``control/start`` message, checked before any service acts on it, and the run's identity.

A run id (:func:`new_run_id`: 12 lowercase hex characters from :mod:`secrets`) is chosen when a run starts
(``twinsync up``, or a plant started alone); it travels in the start message's body (``run_id``) and is written in
the run log's metadata (``run_id``), so that a log, its segments and its control file belong to one run only.
"""

from __future__ import annotations

import re
import secrets

MAX_SAMPLES = 10**8  # no run is longer (11.6 days at 100 Hz): a bound for sample indices before n is known
_RUN_ID = "[0-9a-f]{8,32}"  # a run id: 8 to 32 lowercase hex characters
RUN_ID_PATTERN = f"^{_RUN_ID}$"  # ... as a JSON Schema pattern
RUN_ID_HEX = 12  # characters of a run id chosen here (48 random bits)


def new_run_id() -> str:
    """A fresh random run id (:data:`RUN_ID_HEX` lowercase hex characters)."""
    return secrets.token_hex(RUN_ID_HEX // 2)


def run_id_for(secret: bytes) -> str:
    """The run id of a run secret: the first :data:`RUN_ID_HEX` hex digits of the id its MAC carries
    (:func:`twinsync.wire.auth.run_id_of`), so the log's run and the messages' run are one."""
    from twinsync.wire.auth import run_id_of

    return run_id_of(secret).hex()[:RUN_ID_HEX]


def check_run_id(text: str) -> str:
    """``text`` if it is a run id (:data:`RUN_ID_PATTERN`), else ValueError (one line, the text cut)."""
    if not (isinstance(text, str) and re.fullmatch(_RUN_ID, text)):
        shown = repr(text[:40] + ("..." if len(text) > 40 else "")) if isinstance(text, str) else type(text).__name__
        raise ValueError(f"not a run id: {shown} (8 to 32 lowercase hex characters)")
    return text


def start_problem(body: object) -> str | None:
    """What is wrong with a start message's body (None: it is a :class:`twinsync.wire.messages.StartBody`, so its n,
    t0_ns and Ts are usable): ``n`` a whole number of samples in 1..MAX_SAMPLES, ``t0_ns`` a non-negative Unix
    time in ns, ``Ts`` the wall period in (0, 3600) s, ``run_id`` (if given) a run id, every other field of the
    right type, none unknown."""
    from twinsync.wire.messages import Control, WireError, control_body

    if not isinstance(body, dict):
        return f"start message whose body is not a JSON object ({type(body).__name__})"
    try:
        control_body(Control("", "start", body))
    except WireError as exc:
        return f"start message with a bad body ({str(exc).removeprefix('control start body: ')})"
    return None


__all__ = ["MAX_SAMPLES", "RUN_ID_HEX", "RUN_ID_PATTERN", "check_run_id", "new_run_id", "run_id_for", "start_problem"]
