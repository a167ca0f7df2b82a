"""See or change the uplink of a running system: the proxy's netem profile, over Zenoh.

``twinsync net get`` prints the link the proxy applies now (the sample it took effect at, the profile as
``tc netem`` arguments, and with --json every field). ``twinsync net set loss=10% jitter=10ms`` changes fields
(netem's names and units: delay=40ms, loss=2.5%, rate=1mbit, outages=20s-22s ...); ``--profile NAME`` switches
to a built-in profile (paper, wifi-bursty, cellular, congested, outage, flapping) and ``--file F`` to a profile
TOML, with any assignments on top. A change is validated whole by the proxy: an invalid one is refused with
one line (exit 2) and the running profile stays; a valid one applies from the next uplink sample, which the
reply names, and the evaluator logs it (``/net`` in the MCAP file; the run's table splits by profile).

Which run: ``twinsync up`` leaves ``control-<namespace>-<plant>-<run id>.json`` beside its log (``runs/`` by
default) with the proxy's endpoint and the path of the run secret, while it runs; with several runs of that
namespace and plant up, ``--run-id`` picks one. ``--connect ENDPOINT`` (e.g. ``tcp/127.0.0.1:7447``) reaches any
other, with ``--secret FILE`` (the run's) or ``--insecure`` (a proxy started with ``--insecure``). The query is a
Zenoh ``get`` on ``<namespace>/<plant>/net`` with a JSON payload (none to read): ``{"assign": "loss=10%"}``,
``{"set": {"loss": 0.1}}`` or ``{"profile": "wifi-bursty"}``, carrying the run's MAC (:mod:`twinsync.wire.auth`); a
reply without the run's MAC is not taken.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
from pathlib import Path

from twinsync.config import ConfigError, RunConfig
from twinsync.services.cli import args as ca

RUN_DIR = Path("runs")


def control_file(folder: Path, namespace: str, plant: str, run_id: str) -> Path:
    """Where ``twinsync up`` records how to reach a running system's link control (one file per run)."""
    return folder / f"control-{namespace}-{plant}-{run_id}.json"


def find_control_file(folder: Path, namespace: str, plant: str, run_id: str | None) -> Path:
    """The control file of the run of ``namespace``/``plant`` that is up (``run_id``: that run's); UsageError (one
    line) if there is none, or several and no ``run_id`` to choose."""
    if run_id is not None:
        path = control_file(folder, namespace, plant, run_id)
        if not path.is_file():
            raise ca.UsageError(f"no running `twinsync up` of run {run_id} for {namespace}/{plant} ({path} not found)")
        return path
    found = [p for p in sorted(folder.glob(f"{glob.escape(f'control-{namespace}-{plant}-')}*.json"))
             if _running(p)]
    if not found:
        pattern = control_file(folder, namespace, plant, "<run id>")
        raise ca.UsageError(f"no running `twinsync up` for {namespace}/{plant} (no {pattern}; give --connect "
                            "ENDPOINT)")
    if len(found) > 1:
        ids = ", ".join(p.stem.rsplit("-", 1)[-1] for p in found)
        raise ca.UsageError(f"{len(found)} runs of {namespace}/{plant} are up (run ids {ids}): give --run-id ID")
    return found[0]


def _running(path: Path) -> bool:
    """A control file whose ``twinsync up`` is still running (its ``pid`` alive; a file without one: assumed)."""
    try:
        pid = json.loads(path.read_text()).get("pid")
    except (OSError, ValueError, AttributeError):
        return True  # (read again, and refused with its reason, by the caller)
    if type(pid) is not int or pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("get", "set"), help="get: print the link; set: change it")
    p.add_argument("assignments", nargs="*", metavar="FIELD=VALUE",
                   help="set: netem fields with units, e.g. loss=10%% jitter=10ms delay=80ms")
    p.add_argument("--profile", default=None, metavar="NAME", help="set: switch to a built-in profile first")
    p.add_argument("--file", type=Path, default=None, metavar="F", help="set: switch to a profile TOML file first")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="the proxy's zenoh endpoint (default: from runs/control-<namespace>-<plant>-<run id>.json)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a zenoh client configuration (a secure deployment's operator.json5: its certificate)")
    p.add_argument("--secret", type=Path, default=None, metavar="FILE",
                   help="the run secret (default: the one `twinsync up` names in its control file)")
    p.add_argument("--insecure", action="store_true", help="no message authentication (a proxy run with --insecure)")
    p.add_argument("--namespace", default=RunConfig.namespace, help="the run's namespace (default %(default)s)")
    p.add_argument("--plant", default=RunConfig.plant_id, help="the run's plant id (default %(default)s)")
    p.add_argument("--run-id", default=None, metavar="ID",
                   help="the run (as `twinsync up` names it) when several of this namespace and plant are up")
    p.add_argument("--run-dir", type=Path, default=RUN_DIR, help="where `twinsync up` left its control file")
    p.add_argument("--timeout", type=ca.non_negative_float, default=5.0, help="s to wait for the proxy (default 5)")
    p.add_argument("--json", action="store_true", help="print the proxy's reply as JSON")


def request_of(args: argparse.Namespace) -> dict | None:
    """The change to send (None for get), checked here first so a typo never leaves the machine."""
    from twinsync.link.netem import load_profile, parse_assignments, profile_names

    if args.action == "get":
        if args.assignments or args.profile or args.file:
            raise ca.UsageError("get takes no assignments, --profile or --file (did you mean set?)")
        return None
    if not (args.assignments or args.profile or args.file):
        raise ca.UsageError("set needs FIELD=VALUE assignments, --profile NAME or --file F")
    if args.profile and args.file:
        raise ca.UsageError("give --profile or --file, not both")
    req: dict = {}
    try:
        if args.assignments:
            parse_assignments(args.assignments)
            req["assign"] = " ".join(args.assignments)
        if args.profile:  # a built-in name travels as a name; a file is read here and travels as its fields
            prof = load_profile(args.profile)
            req["profile"] = args.profile if args.profile in profile_names() else prof.to_dict()
        if args.file:
            req["profile"] = load_profile(args.file).to_dict()
    except ConfigError as exc:
        raise ca.UsageError(str(exc)) from None
    return req


def endpoints_of(args: argparse.Namespace) -> list[str]:
    """Where the proxy is: --connect, or the control file of a running ``twinsync up`` (whose secure deployment
    also names the operator's zenoh configuration: taken unless --zenoh-config is given)."""
    if args.connect:
        return list(args.connect)
    path = find_control_file(args.run_dir, args.namespace, args.plant, args.run_id)
    try:
        rec = json.loads(path.read_text())
        eps = rec["endpoints"]
        if not (isinstance(eps, list) and eps and all(isinstance(e, str) for e in eps)):
            raise ValueError("no endpoints")
        if args.zenoh_config is None and isinstance(rec.get("zenoh_config"), str):
            args.zenoh_config = rec["zenoh_config"]
        if args.secret is None and not args.insecure and isinstance(rec.get("secret"), str):
            args.secret = Path(rec["secret"])
    except FileNotFoundError:
        raise ca.UsageError(f"no running `twinsync up` for {args.namespace}/{args.plant} ({path} not found; "
                            "give --connect ENDPOINT)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ca.UsageError(f"cannot read {path} ({exc}); give --connect ENDPOINT") from None
    return eps


def run_auth_of(args: argparse.Namespace):
    """The run's message authentication (:class:`twinsync.wire.auth.RunAuth`), None with ``--insecure``; UsageError
    (one line) without a secret or with one that cannot be used."""
    from twinsync.wire.auth import RunAuth, SecretError

    if args.insecure:
        if args.secret is not None:
            raise ca.UsageError("give --secret FILE or --insecure, not both")
        return None
    if args.secret is None:
        raise ca.UsageError("no run secret: give --secret FILE (the run's), or --insecure for a proxy run without "
                            "message authentication")
    try:
        return RunAuth.from_file(args.secret)
    except SecretError as exc:
        raise ca.UsageError(str(exc)) from None


def query(endpoints: list[str], key: str, payload: bytes | None, timeout_s: float,
          zenoh_config: str | None = None, auth=None) -> tuple[bool, dict] | None:
    """One Zenoh get on ``key`` (with the run's MAC: ``auth``, a :class:`twinsync.wire.auth.RunAuth`): (ok, the
    reply's JSON), or None if nothing answered (a good reply without the run's MAC is passed over)."""
    from twinsync.services.runtime.session import error_problem
    from twinsync.transport.zenoh_session import SessionSettings, session_scope

    settings = SessionSettings(mode="client", connect=[] if zenoh_config else endpoints, config_file=zenoh_config)
    attachment = None if auth is None else auth.tag(key, payload or b"")
    with session_scope(settings) as session:
        for reply in session.get(key, payload=payload, attachment=attachment, timeout=timeout_s):
            sample = reply.ok if reply.ok is not None else reply.err
            if reply.ok is None:
                if error_problem(auth, key, sample) is not None:
                    continue  # an error reply without the run's MAC: not the run's proxy
            elif auth is not None:
                att = sample.attachment
                if auth.check(str(sample.key_expr), sample.payload.to_bytes(),
                              None if att is None else att.to_bytes()) is not None:
                    continue  # not the run's proxy
            try:
                body = json.loads(sample.payload.to_bytes())
            except ValueError:
                body = {"error": sample.payload.to_string()}
            return reply.ok is not None, body if isinstance(body, dict) else {"reply": body}
    return None


def run(args: argparse.Namespace) -> int:
    from twinsync.wire.messages import Keys

    req = request_of(args)
    try:
        keys = Keys(args.namespace, args.plant)
    except ValueError as exc:
        raise ca.UsageError(str(exc)) from None
    eps = endpoints_of(args)
    auth = run_auth_of(args)
    try:
        got = query(eps, keys.net, None if req is None else json.dumps(req).encode(), args.timeout,
                    args.zenoh_config, auth)
    except Exception as exc:  # noqa: BLE001 - a zenoh configuration error (a bad endpoint) is the user's input
        why = str(exc).split(" at /")[0].strip()
        raise ca.UsageError(f"cannot reach {', '.join(eps)} ({why})") from None
    if got is None:
        ca.progress(f"net: no proxy answered on {keys.net} via {', '.join(eps)} within {args.timeout:g} s")
        return 1
    ok, body = got
    if not ok:
        raise ca.UsageError(str(body.get("error", body)))
    if args.json:
        ca.print_json(body)
    else:
        what = "changed; applies from" if req is not None else "from"
        print(f"{keys.net}: {what} sample {body.get('k')}: {body.get('label')} "
              f"({body.get('changes', 0)} change(s) so far)")
    return 0
