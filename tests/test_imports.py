"""What the services import before their first sample: their start-up CPU is most of a lockstep run's wall time
(issue 10), so what only scores, identifies or plots stays out of them until it is used."""

import json
import os
import subprocess
import sys

import pytest

from twinsync.diagnostics.bytecode import with_bytecode_cache

# never in a service process: heavy libraries the data path does not use
NO_SERVICE_IMPORTS = ("scipy", "matplotlib", "filterpy", "control", "twinsync.studies.experiment",
                      "twinsync.scoring.bound", "twinsync.sysid.armax", "twinsync.report.plots",
                      "twinsync.logs.segments")
# besides, per service: what it needs only after the run or never (the evaluator scores with local_loop, reads no log)
NOT_IN = {"evaluator": ("twinsync.plant.loop", "twinsync.monitor.health", "twinsync.twins", "mcap.reader",
                        "mcap.stream_reader"),
          "proxy": ("twinsync.twins",), "plant": ("twinsync.twins", "twinsync.logs.mcap_log"),
          "twin": ("twinsync.logs.mcap_log",)}


def modules_after(code: str) -> set[str]:
    """The modules in ``sys.modules`` of a fresh interpreter after running ``code``."""
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport json, sys; print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True, env=with_bytecode_cache(dict(os.environ)))
    return set(json.loads(out.stdout))


@pytest.mark.parametrize("service", sorted(NOT_IN))
def test_a_service_imports_only_what_its_data_path_needs(service):
    mods = modules_after(f"import twinsync.services.single.{service}")
    assert f"twinsync.services.single.{service}" in mods
    bad = sorted(m for m in mods for top in NO_SERVICE_IMPORTS + NOT_IN[service] if m == top or m.startswith(top + "."))
    assert not bad, f"the {service} service imports {bad} at start-up"


def test_up_checks_the_log_path_without_the_log_readers():
    mods = modules_after("from twinsync.services.cli.commands import up\n"
                         "from twinsync.logs.segment_paths import segments_of")
    assert not {"numpy", "mcap", "twinsync.logs.run_log", "twinsync.logs.segments"} & mods
