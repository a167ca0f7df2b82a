"""edge service (``twinsync edge opcua``): a run's plant is an OPC UA server's nodes. It stands in for the plant
service (its role, its keys, the run's MAC): the proxy, twin and evaluator run unchanged against it.

Before anything starts, :func:`probe` connects (security and user as ``[edge.opcua]`` says), reads every configured
node and checks its data type and EngineeringUnits against the run's (u rad, y m, the truth's r m, rdot m/s,
setpoint m, off_beam Boolean): an unreachable endpoint, an unknown node id, a node of the wrong type or unit, a
certificate refused: one line naming it, exit 2. Then it waits for the proxy, twin and evaluator, subscribes (one
subscription, publishing interval and sampling interval Ts, a queue of ``QUEUE_S`` of samples per node, the
trigger StatusValueTimestamp: a repeated value is a new sample) and stamps what comes with :class:`Stamper`
(k and t from the source timestamps; refusals and gaps counted, on ``/rejected`` and in its last line). The start
goes out with the first sample. Real time: sample k goes out at t0 + k Ts, t0 = the first sample's arrival plus
``LEAD_S`` (the OPC UA path's latency and jitter absorbed: the run's timing is the plant's); lockstep: in batches,
at the evaluator's credit. The run ends after n samples (the run's duration), or -- the server gone for
``give_up_s`` -- with what came (exit 3, incomplete). Meanwhile its client connects and subscribes again (the gap
counted). SIGTERM / Ctrl-C: the OPC UA client and the Zenoh session closed.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections import deque
from pathlib import Path

from twinsync.config import OpcuaEdgeConfig
from twinsync.edge.opcua import SIGNALS, TRUTH, Stamped, Stamper, unit_problem
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.edge.ua import unix_ns
from twinsync.services.runtime.credit_sender import CreditSender
from twinsync.services.runtime.shell import (
    INCOMPLETE_EXIT,
    BadInput,
    ServiceParser,
    Shell,
    add_common_arguments,
    exit_service,
    get,
    run_service,
)
from twinsync.services.single.plant import serve_retained, start_body
from twinsync.wire.messages import Control, TruthSample, UplinkSample, encode, encode_messages_batch

LEAD_S = 0.25  # real time: s from the first sample's arrival to t0 (covers the start's lead and the OPC UA path)
QUEUE_S = 5.0  # s of samples the server queues per monitored item
RECONNECT_S = 1.0  # s of silence before the edge asks whether the server is there; s between reconnect attempts
def _password(oc: OpcuaEdgeConfig) -> str | None:
    if not oc.password_file:
        return None
    try:
        return Path(oc.password_file).read_text().strip()
    except OSError as exc:
        raise BadInput(f"edge.opcua.password_file: cannot read {oc.password_file} ({exc.strerror})") from None


async def connect(oc: OpcuaEdgeConfig):
    """A connected asyncua client of ``[edge.opcua]`` (BadInput naming what failed)."""
    from asyncua import Client, ua

    client = Client(oc.endpoint, timeout=oc.timeout_s)
    client.application_uri = "urn:twinsync:edge"
    if oc.user:
        client.set_user(oc.user)
        client.set_password(_password(oc) or "")
    if oc.security != "None":
        for key in ("certificate", "private_key", "server_certificate"):
            if not Path(getattr(oc, key)).is_file():
                raise BadInput(f"edge.opcua.{key}: no file {getattr(oc, key)}")
        from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

        try:
            await client.set_security(SecurityPolicyBasic256Sha256, oc.certificate, oc.private_key,
                                      server_certificate=oc.server_certificate,
                                      mode=ua.MessageSecurityMode.SignAndEncrypt)
        except (ValueError, OSError, ua.UaError) as exc:
            raise BadInput(f"edge.opcua: the certificates cannot be used ({exc})") from None
    try:
        await asyncio.wait_for(client.connect(), oc.timeout_s)
    except TimeoutError:
        if oc.security != "None":  # (a server that refuses a certificate says so in its log, to the client nothing)
            raise BadInput(f"edge.opcua.certificate: {oc.endpoint} did not accept this client in {oc.timeout_s:g} s "
                           f"(is {oc.certificate} one the server trusts?)") from None
        raise BadInput(f"edge.opcua.endpoint: {oc.endpoint} did not answer in {oc.timeout_s:g} s") from None
    except OSError as exc:
        raise BadInput(f"edge.opcua.endpoint: cannot reach {oc.endpoint} ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 -- asyncua's refusals (security, certificate, user) come in many types
        why = str(exc) or type(exc).__name__
        what = "certificate" if oc.security != "None" else "user" if oc.user else "endpoint"
        raise BadInput(f"edge.opcua.{what}: {oc.endpoint} refused the connection ({why})") from None
    return client


async def check_nodes(client, oc: OpcuaEdgeConfig) -> None:
    """Every configured node exists and carries its signal's type and unit (BadInput naming the first that does
    not)."""
    from asyncua import ua

    numbers = {ua.NodeId(ua.ObjectIds.Double), ua.NodeId(ua.ObjectIds.Float)}
    for signal, nid in oc.nodes.items():
        try:
            node = client.get_node(nid)
            dtype = await node.read_data_type()
        except ua.UaStatusCodeError as exc:
            raise BadInput(f"edge.opcua.{signal}: node {nid} is unknown to the server ({type(exc).__name__})") \
                from None
        except (ValueError, ua.UaError) as exc:
            raise BadInput(f"edge.opcua.{signal}: {nid!r} is not a node id ({exc})") from None
        eu = None
        if SIGNALS[signal] is not None:
            try:
                eu = (await (await node.get_child("0:EngineeringUnits")).read_value()).UnitId
            except (ua.UaStatusCodeError, AttributeError):
                eu = None
        if (why := unit_problem(signal, eu, dtype == ua.NodeId(ua.ObjectIds.Boolean), dtype in numbers)) is not None:
            raise BadInput(f"edge.opcua.{signal}: node {nid} {why}")


def probe(oc: OpcuaEdgeConfig) -> None:
    """Connect, check the nodes, disconnect: BadInput with one line if anything is wrong (bounded by timeout_s)."""
    from twinsync.services.edge.ua import quiet

    quiet()

    async def go():
        client = await connect(oc)
        try:
            await check_nodes(client, oc)
        finally:
            try:
                await asyncio.wait_for(client.disconnect(), oc.timeout_s)
            except Exception:  # noqa: BLE001,S110 -- a server gone while we left it: nothing to close
                pass

    asyncio.run(go())


class Source:
    """The configured nodes' values, from a subscription on a thread of its own: ``items`` gets (signal, value,
    source ns, good) per value, ``("#", why, None, False)`` if the first connection is refused. A lost connection is
    made again, and the subscription with it."""

    def __init__(self, oc: OpcuaEdgeConfig, Ts: float) -> None:
        self.oc, self.Ts = oc, Ts
        self.items: queue.Queue = queue.Queue()
        self.loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self.subscribed = threading.Event()
        self._thread = threading.Thread(target=self.loop.run_until_complete, args=(self._run(),), name="opcua-edge",
                                        daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        """Connect and subscribe; on a lost connection (an error, or a silence the server does not answer through)
        connect and subscribe again, every RECONNECT_S, until closed. A first connection refused ends it."""
        self._stop = asyncio.Event()
        first = True
        while not self._stop.is_set():
            try:
                client = await connect(self.oc)
            except BadInput as exc:
                if first:
                    self.items.put(("#", str(exc), None, False))
                    return
                await asyncio.sleep(RECONNECT_S)  # (gone still: the caller counts the silence)
                continue
            first = False
            try:
                await self._follow(client)
            except Exception:  # noqa: BLE001,S110 -- the connection is lost, however asyncua says it: again
                pass
            finally:
                try:
                    await asyncio.wait_for(client.disconnect(), 1.0)
                except Exception:  # noqa: BLE001,S110 -- the server is gone: nothing to close
                    pass

    async def _follow(self, client) -> None:
        """One connection's subscription: its values into ``items`` until closed (or the connection is lost: an
        exception)."""
        from asyncua import ua

        ms = self.Ts * 1000
        sub = await client.create_subscription(ms, None, queue_maxsize=1_000_000)
        flt = ua.DataChangeFilter(Trigger=ua.DataChangeTrigger.StatusValueTimestamp)
        size = min(10_000, max(16, round(QUEUE_S / self.Ts)))
        nodes = {signal: client.get_node(nid) for signal, nid in self.oc.nodes.items()}
        handles = {node.nodeid: signal for signal, node in nodes.items()}
        await sub.create_monitored_items([sub._make_monitored_item_request(
            node, ua.AttributeIds.Value, flt, size, ua.MonitoringMode.Reporting, ms) for node in nodes.values()])
        self.subscribed.set()
        put, quiet_since = self.items.put, time.monotonic()
        state = client.get_node(ua.ObjectIds.Server_ServerStatus_State)
        while not self._stop.is_set():
            ev = await sub.next_event(0.1)
            if ev is None or not hasattr(ev, "node"):
                if time.monotonic() - quiet_since > RECONNECT_S:  # silent: is the server there?
                    await asyncio.wait_for(state.read_value(), RECONNECT_S)
                    quiet_since = time.monotonic()
                continue
            quiet_since = time.monotonic()
            v = ev.data.monitored_item.Value
            put((handles[ev.node.nodeid], ev.value, unix_ns(v.SourceTimestamp), v.StatusCode.is_good()))

    def close(self) -> None:
        """Unsubscribe and disconnect (bounded by timeout_s)."""
        if self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(self.oc.timeout_s + 1.0)


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.edge.opcua", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    add_common_arguments(p)
    p.add_argument("--done-timeout", type=float, default=30.0, help="s to wait for the evaluator at the end")
    return p


class _Out:
    """The run's side of the edge: the start (with the first sample), the samples as the clock says, the end."""

    def __init__(self, sh: Shell, truth: bool) -> None:
        self.sh, self.truth, self.cfg = sh, truth, sh.cfg
        self.realtime = self.cfg.clock == "realtime"
        self.retained = serve_retained(sh)
        self.evaluator = sh.watch("evaluator")
        self.credit = None if self.realtime else CreditSender(sh, self.evaluator)
        self.t0_ns: int | None = None
        self.due: deque[Stamped] = deque()
        self.off_beam, self.first_off = 0, None

    def start(self) -> None:
        sh = self.sh
        self.t0_ns = time.time_ns() + int((LEAD_S if self.realtime else 0) * 1e9)
        msg = Control(sh.keys.plant, "start", start_body(sh, self.t0_ns, self.cfg.n_samples))
        self.retained["start"] = encode(msg)
        sh.publish(sh.keys.control("start"), msg)

    def _messages(self, s: Stamped) -> tuple[UplinkSample, TruthSample | None]:
        v, plant = s.values, self.sh.keys.plant
        up = UplinkSample(plant, s.k, s.t, v["u"], v["y"], time.time_ns())
        if not self.truth:
            return up, None
        if v["off_beam"]:
            self.off_beam += 1
            self.first_off = s.t if self.first_off is None else self.first_off
        return up, TruthSample(plant, s.k, s.t, v["r"], v["rdot"], v["u"], v["y"], v["setpoint"], bool(v["off_beam"]))

    def next_due_s(self) -> float:
        """s until the next sample is due (real time), 0.1 if none waits."""
        if not self.due:
            return 0.1
        return max(0.0, (self.t0_ns + round(self.due[0].k * self.cfg.plant.Ts * 1e9) - time.time_ns()) / 1e9)

    def send(self, force: bool = False) -> None:
        """Real time: the samples due by now; lockstep: a batch when one is full (or ``force``), at the credit."""
        sh = self.sh
        if self.realtime:
            while self.due and (force or self.next_due_s() == 0):
                up, truth = self._messages(self.due.popleft())
                sh.publish(sh.keys.uplink, up)
                if truth is not None:
                    sh.publish(sh.keys.truth, truth)
            return
        B = self.cfg.lockstep.batch
        while len(self.due) >= B or (force and self.due):
            batch = [self.due.popleft() for _ in range(min(B, len(self.due)))]
            self.credit.wait_for_credit(batch[-1].k + 1)
            pairs = [self._messages(s) for s in batch]
            sh.publisher(sh.keys.batch("uplink")).put(encode_messages_batch(sh.keys.plant, "uplink",
                                                                            [u for u, _ in pairs]))
            if self.truth:
                sh.publisher(sh.keys.batch("truth")).put(encode_messages_batch(sh.keys.plant, "truth",
                                                                               [t for _, t in pairs]))

    def end(self, published: int) -> None:
        sh = self.sh
        msg = Control(sh.keys.plant, "end", {"n": published, "samples_off_beam": self.off_beam,
                                             "first_off_beam_s": self.first_off})
        self.retained["end"] = encode(msg)
        sh.publish(sh.keys.control("end"), msg)
        sh.report_final()


def body(sh: Shell) -> int:
    cfg = sh.cfg
    if cfg.edge is None:
        raise BadInput("the run's configuration has no [edge.opcua] section")
    oc = cfg.edge.opcua
    probe(oc)
    n, Ts = cfg.n_samples, cfg.plant.Ts
    truth = all(s in oc.nodes for s in TRUTH)
    stamper = Stamper(Ts, tuple(oc.nodes), jitter=oc.jitter)
    ctl = sh.subscribe(sh.keys.control("done"))
    out = _Out(sh, truth)
    sh.announce("plant")
    sh.wait_for({"proxy", "twin", "evaluator"})
    source = Source(oc, Ts)
    try:
        complete = _run(sh, source, stamper, out, n, oc)
    finally:
        source.close()
    print(f"edge: {stamper.summary()} of {n}", flush=True)
    return 0 if sh.wait_done(ctl, sh.args.done_timeout, out.evaluator) and complete else INCOMPLETE_EXIT


def _run(sh: Shell, source: Source, stamper: Stamper, out: _Out, n: int, oc: OpcuaEdgeConfig) -> bool:
    """Samples in until the run's n (True) or the server gone for give_up_s (False); then the end."""
    if not source.subscribed.wait(oc.timeout_s + 1.0) and source.items.empty():
        raise BadInput(f"edge.opcua.endpoint: no subscription on {oc.endpoint} in {oc.timeout_s:g} s")
    print(f"edge: subscribed to {len(oc.nodes)} nodes of {oc.endpoint}; {n} samples, Ts {stamper.Ts * 1000:g} ms, "
          f"clock {sh.cfg.clock}", flush=True)
    last_value, quiet_said, counted = time.monotonic(), False, {}
    complete = True
    while stamper.last < n - 1:
        item = get(source.items, out.next_due_s() if out.realtime else 0.1)
        if item is not None:
            signal, value, source_ns, good = item
            if signal == "#":
                print(f"edge: {value}; the run ends with what came", flush=True)
                complete = False
                break
            last_value, quiet_said = time.monotonic(), False
            for s in stamper.offer(signal, value, source_ns, good):
                if s.k >= n:
                    break
                if out.t0_ns is None:
                    out.start()
                out.due.append(s)
        elif time.monotonic() - last_value > oc.give_up_s:
            print(f"edge: no value from {oc.endpoint} for {oc.give_up_s:g} s; the run ends with what came", flush=True)
            complete = False
            break
        elif not quiet_said and time.monotonic() - last_value > max(1.0, 20 * stamper.Ts):
            print(f"edge: no value from {oc.endpoint} for {time.monotonic() - last_value:.1f} s: waiting for it "
                  f"(up to {oc.give_up_s:g} s; connecting again every {RECONNECT_S:g} s)", flush=True)
            quiet_said = True
        out.send(force=not out.realtime and source.items.empty())
        _tell(sh, stamper, counted, oc.endpoint)
    out.send(force=True)
    if out.t0_ns is None:
        out.start()
    stamper.finish(n)
    _tell(sh, stamper, counted, oc.endpoint)
    out.end(stamper.published)
    return complete


def _tell(sh: Shell, stamper: Stamper, told: dict[str, int], endpoint: str) -> None:
    """The stamper's new refusals and gaps, counted as the service's rejections (on ``/rejected``, by reason)."""
    for why, count in stamper.counts.items():
        if count > told.get(why, 0):
            sh.reports.count_bad(f"opcua/{endpoint}"[:120], why, stamper.last + 1, times=count - told.get(why, 0))
            told[why] = count


def main(argv: list[str] | None = None) -> int:
    return run_service("plant", parser(), body, argv, open_at_once=True)


if __name__ == "__main__":
    exit_service(main())
