"""A fleet run's refusals counted exactly (issue 21, item 4): every fleet service sends its final counts before
its last message, and the fleet evaluator logs each service's reports on ``/rejected`` and adds them up in the
run's summary -- a sharded fleet's twin processes each apart (``twin-t0``, ``twin-t1``)."""

from __future__ import annotations

import json
import time
import uuid

import pytest
import zenoh

from tests.system import twinsync
from twinsync.config import RunConfig
from twinsync.fleet.spec import fleet_of_size
from twinsync.wire.auth import RunAuth


@pytest.mark.parametrize("sharded", [False, True], ids=["one-twin", "sharded"])
def test_a_flood_on_a_fleet_is_counted_exactly_per_service_in_the_summary_and_the_log(tmp_path, model_file, sharded):
    """An independent session floods the waiting fleet services with N forged fleet messages (no MAC, a random tag,
    a cut one) and M malformed frames with the run's MAC; after the run each service's count is exactly what it
    was sent, the summary adds them up, the log's /rejected records give the same sum, and the run is complete."""
    from twinsync.logs.mcap_log import read_log
    from twinsync.nodes.rejections import from_log
    from twinsync.services.cli.commands.fleet import fleet_commands, log_summary, service_names
    from twinsync.services.runtime.launcher import Launcher, mesh_flags
    from twinsync.transport.zenoh_session import SessionSettings, open_session
    from twinsync.wire.fleet import FleetUplink, encode

    base = RunConfig(seed=2, clock="lockstep", namespace=f"t{uuid.uuid4().hex[:10]}").with_overrides(
        {"scenario.duration_s": 1.0})
    fleet = fleet_of_size(base, 4)
    fleet = fleet.sharded(4, 2) if sharded else fleet
    names = service_names(fleet)
    mesh = mesh_flags(names + ["flood"])
    log = tmp_path / "fleet.mcap"
    cmds = fleet_commands(fleet=fleet, folder=tmp_path, model=model_file, log=log, mesh=mesh, ready_timeout=30)
    plant = cmds.pop("plant")
    launcher = Launcher(colour=False)
    for name, argv in cmds.items():
        launcher.start(name, argv)
    prefix = f"{base.namespace}/fleet"
    twins = [n for n in names if n.startswith("twin")]
    N, M = 1200, 7
    s = open_session(SessionSettings(listen=[mesh["flood"][1]], connect=mesh["flood"][3::2]))
    try:
        deadline = time.monotonic() + 60
        while set(cmds) - {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in s.liveliness().get(f"{prefix}/alive/*")
                           if r.ok}:
            assert time.monotonic() < deadline and not launcher.poll(), launcher.events
            time.sleep(0.05)
        auth = RunAuth.from_file(tmp_path / "run.secret")
        cloud = f"{prefix}/cloud" if not sharded else None  # (sharded: each worker its buckets' keys)
        targets = [f"{prefix}/uplink", f"{prefix}/control/start"] + ([cloud] if cloud else [])
        sent = dict.fromkeys(targets, 0)
        payload = encode(FleetUplink(0, 0.0, 0, [0.0] * 4, [0.1] * 4))
        for i in range(N):
            key = targets[i % len(targets)]
            att = (None, auth.run + bytes(16), bytes(7))[i % 3]
            s.put(key, payload, attachment=att, congestion_control=zenoh.CongestionControl.BLOCK)
            sent[key] += 1
        if cloud:
            for _ in range(M):  # the run's MAC on what no service sends
                s.put(cloud, b"{not json", attachment=auth.tag(cloud, b"{not json"),
                      congestion_control=zenoh.CongestionControl.BLOCK)
        launcher.start("plant", plant)
        codes = launcher.wait(120)
    finally:
        s.close()
        launcher.stop()
    assert set(codes.values()) == {0}, (codes, "".join(launcher.children["evaluator"].lines)[-2000:])
    control = sent[f"{prefix}/control/start"]
    want = {"evaluator": {"bad-mac": N} | ({"malformed": M} if cloud else {}),
            "proxy": {"bad-mac": sent[f"{prefix}/uplink"] + control}}
    for t in twins:
        want[t] = {"bad-mac": control + (sent[cloud] if cloud else 0)} | ({"malformed": M} if cloud else {})
    result = log_summary(log)
    assert result["rejected"] == {"total": sum(sum(c.values()) for c in want.values()), "by_service": want}
    assert result["fleet"]["bad_messages"] == result["rejected"]["total"]
    assert result["fleet"]["complete"]
    data = read_log(str(log))
    assert from_log(o for _, _, o in data.messages("/rejected")) == result["rejected"]  # the records add up
    assert data.counts["/rejected"] < 60  # a flood is a handful of reports
    r = twinsync("report", str(log), "--json")  # from the log alone: the same counts
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["rejected"] == result["rejected"]
    text = twinsync("report", str(log))
    assert f"{result['rejected']['total']} messages refused (evaluator " in text.stdout, text.stdout
