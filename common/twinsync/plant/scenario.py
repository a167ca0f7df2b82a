"""Scenarios: the built-in setpoint profiles by name, or a ``[scenario]`` table read from a TOML file.

A scenario is a :class:`~twinsync.config.ScenarioConfig` (the ``[scenario]`` section of a run
configuration). A scenario file holds that section's keys at its top level, checked as strictly as a whole
configuration (an unknown key such as ``[[stepz]]`` is refused)::

    name = "paper"
    duration_s = 50.0
    r0 = 0.0
    [[steps]]          # setpoint steps: value (m) from time (s)
    t = 0.0
    value = 1.0
    [[ramps]]          # ramps added to the setpoint: slope (m/s) from time (s)
    t = 25.0
    slope = 0.01
"""

from __future__ import annotations

from pathlib import Path

from twinsync import toml_input
from twinsync.config import ConfigError, IdentifyConfig, Ramp, ScenarioConfig, Step, build_section

Scenario = ScenarioConfig
__all__ = ["BUILTIN", "PAPER", "Ramp", "Scenario", "Step", "identification_scenario", "load_scenario"]

PAPER = ScenarioConfig()  # the defaults are the paper's: setpoint 1.0 m, +0.01 m/s from 25 s, 50 s


def identification_scenario(ident: IdentifyConfig | None = None) -> ScenarioConfig:
    """Closed-loop identification experiment: setpoint steps over the beam plus a PRBS dither (rad)."""
    return (ident or IdentifyConfig()).scenario()


BUILTIN: dict[str, ScenarioConfig] = {"paper": PAPER, "identify": identification_scenario()}


def load_scenario(name_or_path: str) -> ScenarioConfig:
    """A built-in scenario by name, or one read from a TOML file; ConfigError names the problem."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    path = Path(name_or_path)
    if not path.is_file():
        raise ConfigError("scenario", f"unknown scenario {name_or_path!r} (built-in: {', '.join(BUILTIN)}; "
                                      "or a .toml file)")
    try:
        data = toml_input.read(path, "scenario file")
    except ConfigError as exc:
        raise ConfigError("scenario", exc.problem) from None
    data.setdefault("name", path.stem)
    try:
        return build_section(ScenarioConfig, data, "scenario")
    except ConfigError as exc:
        raise ConfigError(exc.key, f"{exc.problem} (in {path})") from None
