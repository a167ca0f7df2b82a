"""opcua service: the simulated plant as an OPC UA server, beside the plant (``twinsync up --plant-opcua ENDPOINT``).

It follows the plant's truth stream on Zenoh (each sample's u, y, r, rdot, setpoint and off_beam; one message per
sample in real time, batches in lockstep) and serves them as variables of the object ``plant`` (node ids
``ns=2;s=twinsync.<name>``, :data:`~twinsync.services.edge.ua.VARIABLES`), each float with its EngineeringUnits
(UNECE: u C81 radian, y/r/setpoint MTR metre, rdot MTS metre per second), every value of sample k with the source
timestamp t0 + k Ts (the plant's start's t0): a SCADA client (UaExpert) watches the plant, and the edge
(``twinsync edge opcua``) can feed a run from it. ``k`` is the sample index; ``state`` waiting, running or ended.

Security: with ``--certificate`` / ``--private-key`` the only endpoint is Basic256Sha256 sign-and-encrypt, and
``--trust`` names the client certificates it accepts (any other is refused). It ends ``--linger`` s after the
plant's end (a client reads the last samples), or on SIGTERM / Ctrl-C (the server stopped, the session closed).
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

from twinsync.edge.opcua import SIGNALS
from twinsync.services.cli.run_args import add_config_arguments
from twinsync.services.edge.ua import NAMESPACE_URI, der_of, eu_information, node_id, quiet, ua_time
from twinsync.services.runtime.shell import (
    BadInput,
    ServiceParser,
    Shell,
    add_common_arguments,
    exit_service,
    get,
    run_service,
)
from twinsync.wire.messages import Control, TruthSample


class PlantServer:
    """An asyncua server of the plant's variables on its own thread and event loop; :meth:`write` hands it samples
    from any thread (written in order, by one task)."""

    def __init__(self, endpoint: str, certificate: str | None = None, private_key: str | None = None,
                 trust: list[str] | None = None, timeout_s: float = 10.0, plain: bool = False) -> None:
        """``certificate``: Basic256Sha256 sign-and-encrypt only (``plain``: and no security, beside it)."""
        self.endpoint, self.certificate, self.private_key, self.plain = endpoint, certificate, private_key, plain
        self.trusted = {der_of(p) for p in trust or []}
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="opcua-server", daemon=True)
        self._thread.start()
        self._queue: asyncio.Queue | None = None
        self.server = None
        self.nodes: dict = {}  # variable name -> its ua.NodeId
        self._call(self._start(), timeout_s)

    def _call(self, coro, timeout_s: float):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    async def _start(self) -> None:
        from asyncua import Server, ua

        quiet()
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("twinsync simulated plant")
        if self.certificate:
            server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt]
                                       + [ua.SecurityPolicyType.NoSecurity] * self.plain)
            await server.load_certificate(self.certificate)
            await server.load_private_key(self.private_key)
            server.set_certificate_validator(self._validate)
        idx = await server.register_namespace(NAMESPACE_URI)
        plant = await server.nodes.objects.add_object(idx, "plant")
        for name, code in {**SIGNALS, "k": "", "state": ""}.items():
            vt, init = ({"k": (ua.VariantType.Int64, -1), "state": (ua.VariantType.String, "waiting")}.get(name)
                        or ((ua.VariantType.Boolean, False) if code is None else (ua.VariantType.Double, 0.0)))
            var = await plant.add_variable(node_id(name, idx), name, ua.Variant(init, vt))
            if code:
                await var.add_property(0, "EngineeringUnits", eu_information(code))
            if name in SIGNALS:  # no value until the plant's first sample
                await server.write_attribute_value(var.nodeid, ua.DataValue(ua.Variant(init, vt), StatusCode=(
                    ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData))))
            self.nodes[name] = var.nodeid
        await server.start()
        self.server, self._queue = server, asyncio.Queue()
        self._task = self.loop.create_task(self._writer())

    async def _validate(self, cert, _app) -> None:
        from asyncua import ua
        from cryptography.hazmat.primitives import serialization

        if self.trusted and cert.public_bytes(serialization.Encoding.DER) not in self.trusted:
            raise ua.uaerrors.BadCertificateUntrusted

    async def _writer(self) -> None:
        from asyncua import ua

        types = {n: ua.VariantType.Boolean if c is None else ua.VariantType.Double for n, c in SIGNALS.items()}
        while True:
            item = await self._queue.get()
            if isinstance(item, str):
                await self.server.write_attribute_value(self.nodes["state"], ua.DataValue(ua.Variant(
                    item, ua.VariantType.String)))
                continue
            samples, t0_ns, Ts = item
            for s in samples:
                when = ua_time(t0_ns + round(s.k * Ts * 1e9))
                for name, vt in types.items():
                    await self.server.write_attribute_value(self.nodes[name], ua.DataValue(
                        ua.Variant(getattr(s, name), vt), SourceTimestamp=when))
                await self.server.write_attribute_value(self.nodes["k"], ua.DataValue(
                    ua.Variant(s.k, ua.VariantType.Int64), SourceTimestamp=when))

    def write(self, samples: list[TruthSample], t0_ns: int, Ts: float) -> None:
        """Serve ``samples`` (sample k's values with source timestamp t0 + k Ts, ns and s)."""
        self.loop.call_soon_threadsafe(self._queue.put_nowait, (samples, t0_ns, Ts))

    def state(self, state: str) -> None:
        """The run's state: waiting, running or ended."""
        self.loop.call_soon_threadsafe(self._queue.put_nowait, state)

    def watched(self) -> bool:
        """A client has a subscription with monitored items."""
        subs = self.server.iserver.subscription_service.subscriptions if self.server is not None else {}
        return any(sub.monitored_item_srv._monitored_items for sub in list(subs.values()))

    def drained(self) -> bool:
        """Everything handed over is written."""
        return self._queue is not None and self._queue.empty()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the server and its loop (bounded)."""
        try:
            if self.server is not None:
                self.loop.call_soon_threadsafe(self._task.cancel)
                self._call(self.server.stop(), timeout_s)
        except Exception as exc:  # noqa: BLE001 -- a server that cannot stop cleanly is left to the loop's end
            print(f"opcua: stopping the server: {type(exc).__name__}: {exc}", flush=True)
        try:
            self._call(_cancel_tasks(), timeout_s)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(timeout_s)


async def _cancel_tasks() -> None:
    """Every task of the running loop but this one, cancelled and awaited (the server's own, left by its stop)."""
    tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def parser() -> ServiceParser:
    p = ServiceParser(prog="python -m twinsync.services.edge.plant_server", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    add_common_arguments(p)
    o = p.add_argument_group("opc ua")
    o.add_argument("--endpoint", required=True, help="the server's endpoint, e.g. opc.tcp://127.0.0.1:4840/twinsync/")
    o.add_argument("--certificate", default=None, help="the server's certificate (DER or PEM): Basic256Sha256 only")
    o.add_argument("--private-key", default=None, help="its private key (PEM)")
    o.add_argument("--trust", action="append", default=[], metavar="CERT",
                   help="a client certificate it accepts (repeatable; none: any)")
    o.add_argument("--wait-client", type=float, default=0.0, metavar="S",
                   help="up to S s, tell the others it is up (the plant starts) only once a client subscribed")
    o.add_argument("--linger", type=float, default=2.0, help="s it serves after the plant's end (default 2)")
    return p


def _open(args) -> PlantServer:
    """The server, or one line naming what is wrong (BadInput)."""
    if bool(args.certificate) != bool(args.private_key):
        raise BadInput("--certificate and --private-key go together")
    for f in [args.certificate, args.private_key, *args.trust]:
        if f and not Path(f).is_file():
            raise BadInput(f"no file {f}")
    try:
        return PlantServer(args.endpoint, args.certificate, args.private_key, args.trust)
    except (OSError, ValueError, TimeoutError) as exc:
        raise BadInput(f"cannot serve OPC UA on {args.endpoint}: {exc}") from None


def body(sh: Shell) -> int:
    inbox = sh.subscribe(sh.keys.truth)
    for key in (sh.keys.batch("truth"), sh.keys.control("start"), sh.keys.control("end")):
        sh.subscribe(key, into=inbox)
    server = _open(sh.args)
    try:
        print(f"opcua: serving the plant on {sh.args.endpoint}", flush=True)
        until = time.monotonic() + sh.args.wait_client
        while not server.watched() and time.monotonic() < until:
            time.sleep(0.02)
        sh.announce()
        return _follow(sh, inbox, server)
    finally:
        server.stop()


def _follow(sh: Shell, inbox, server: PlantServer) -> int:
    """Serve what the plant sends until its end (and ``--linger`` s after)."""
    start = next((m for key, payload, _ in sh.retained(sh.keys.control("start"))
                  if (m := sh.decode(key, payload, Control)) is not None and sh.check_start(key, m.body)), None)
    if start is not None:
        server.state("running")
    ended_at = None
    while ended_at is None or time.monotonic() < ended_at:
        item = get(inbox, 0.1)
        if item is None:
            continue
        key, payload, _ = item
        if key == sh.keys.truth or key == sh.keys.batch("truth"):
            if start is None:
                continue  # (before the start: no t0 yet; the retained start is asked once at the beginning)
            msgs = ([m] if (m := sh.decode(key, payload, TruthSample)) is not None else []) if key == sh.keys.truth \
                else [m for _, m in sh.decode_items(key, b, TruthSample)] if (b := sh.decode_batch(
                    key, payload, "truth")) is not None else []
            server.write(msgs, int(start.body["t0_ns"]), float(start.body["Ts"]))
        elif (msg := sh.decode(key, payload, Control)) is not None:
            if msg.kind == "start" and sh.check_start(key, msg.body):
                start = msg
                server.state("running")
            elif msg.kind == "end":
                server.state("ended")
                ended_at = time.monotonic() + sh.args.linger
    print("opcua: the plant's run ended; the server stops", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_service("opcua", parser(), body, argv)


if __name__ == "__main__":
    exit_service(main())
