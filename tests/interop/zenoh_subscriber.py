"""A third party's subscriber to a twinsync run, written from docs/wire.md alone: only the ``zenoh`` package and the
standard library (no twinsync, no msgspec).

    python -I zenoh_subscriber.py ENDPOINT NAMESPACE/PLANT [--timeout S] [--secret FILE]

Connects as a Zenoh client to ENDPOINT (a router: ``twinsync up --router``, or the one ``up`` prints), subscribes to
``NAMESPACE/PLANT/**``, decodes every message (a lockstep batch item by item), checks each against the field table of
its type, the CRC of every delivered packet and the attachment's run id (the MAC too, given the run secret), and
after ``control/done`` prints one JSON object: per stream the messages, their distinct sample indices and a SHA-256
over the sorted payloads; the errors found.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import struct
import sys
import threading
import time
import zlib

import zenoh

# docs/wire.md, "Messages": the fields of each type, and those with a default (which may be absent)
FIELDS = {
    "uplink": ("plant k t u y sent_ns v", ""),
    "truth": ("plant k t r rdot u y setpoint off_beam v", ""),
    "link": ("plant k t lost delay_s sent_ns arrival_ns v", "cause copies corrupted"),
    "cloud": ("plant tick packets v", ""),
    "twin": ("plant arch k t y latest_k sent_ns v", "health sync_est alarm stale fault"),
    "net": ("plant k t label profile source sent_ns v", ""),
    "control": ("plant kind body v", ""),
    "credit": ("plant upto v", ""),
    "rejected": ("plant service key reason detail k count v", ""),
    "batch": ("plant stream items v", ""),
}
DELIVERED = ("k t u y sent_ns arrival_ns", "crc")


def fields_problem(obj: dict, required: str, optional: str) -> str | None:
    """What is wrong with the members of ``obj`` against a field table, or None."""
    need, may = set(required.split()), set(optional.split())
    have = set(obj) - {"type"}
    if missing := need - have:
        return f"missing {sorted(missing)}"
    if unknown := have - need - may:
        return f"unknown {sorted(unknown)}"
    return None


def mac_ok(secret: bytes, key: str, payload: bytes, attachment: bytes) -> bool:
    """docs/wire.md, "Authentication": the 24-byte attachment is the run id (8) and BLAKE2b keyed with the secret
    (16-byte digest) over len(key) (4 bytes, big-endian), the key, the run id and the payload."""
    run = hashlib.blake2b(secret, digest_size=8, person=b"twinsync-run-id").digest()
    k = key.encode()
    tag = hashlib.blake2b(len(k).to_bytes(4, "big") + k + run + payload, key=secret, digest_size=16).digest()
    return len(attachment) == 24 and attachment[:8] == run and hmac.compare_digest(attachment[8:], tag)


def canonical(obj: dict) -> bytes:
    """A message in one form whatever wrote it: Python's compact JSON."""
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False).encode()


def crc_of(p: dict) -> int:
    """docs/wire.md, "The CRC"."""
    return zlib.crc32(struct.pack("<Qddd", p["k"] % 2**64, p["t"], p["u"], p["y"]))


class Run:
    """What has arrived of one run."""

    def __init__(self, prefix: str, secret: bytes | None) -> None:
        self.prefix, self.secret = prefix, secret
        self.payloads: dict[str, list[bytes]] = {}
        self.ks: dict[str, set[int]] = {}
        self.errors: list[str] = []
        self.run_ids: set[str] = set()
        self.start_run_id: str | None = None
        self.n: int | None = None  # the run's samples (from its start)
        self.crcs = 0
        self.lock = threading.Lock()
        self.done = threading.Event()

    def error(self, text: str) -> None:
        if len(self.errors) < 20:
            self.errors.append(text)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        att = sample.attachment.to_bytes() if sample.attachment is not None else b""
        with self.lock:
            if len(att) != 24:
                self.error(f"{key}: attachment of {len(att)} bytes")
            self.run_ids.add(att[:8].hex())
            if self.secret is not None and not mac_ok(self.secret, key, payload, att):
                self.error(f"{key}: bad MAC")
            rest = key[len(self.prefix) + 1:].split("/")
            try:
                obj = json.loads(payload)
            except ValueError as exc:
                return self.error(f"{key}: not JSON ({exc})")
            if rest[0] == "batch":
                if obj.get("type") != "batch" or obj.get("stream") != rest[1]:
                    return self.error(f"{key}: not a batch of {rest[1]}")
                if (why := fields_problem(obj, *FIELDS["batch"])) is not None:
                    self.error(f"{key}: batch {why}")
                for item in obj["items"]:
                    self.take(rest[1], item)
            else:
                self.take(rest[0], obj)
                if rest[0] == "control" and obj.get("kind") == "done":
                    self.done.set()

    def take(self, stream: str, obj: dict) -> None:
        """One message of ``stream``, kept in the compact form of Python's json (:func:`canonical`)."""
        if obj.get("type") != stream:
            return self.error(f"{stream}: a message of type {obj.get('type')!r}")
        if obj.get("v") != 1:
            self.error(f"{stream}: wire version {obj.get('v')!r}")
        if (why := fields_problem(obj, *FIELDS[stream])) is not None:
            return self.error(f"{stream}: {why}")
        self.payloads.setdefault(stream, []).append(canonical(obj))
        k = obj.get("tick") if stream == "cloud" else obj.get("k")
        if isinstance(k, int):
            self.ks.setdefault(stream, set()).add(k)
        if stream == "cloud":
            for p in obj["packets"]:
                if (why := fields_problem(p, *DELIVERED)) is not None:
                    self.error(f"cloud packet: {why}")
                elif p.get("crc") is not None:
                    self.crcs += 1
                    if crc_of(p) != p["crc"]:
                        self.error(f"cloud packet k={p['k']}: CRC {p['crc']} is not {crc_of(p)}")
        if stream == "control" and obj["kind"] == "start":
            self.start_run_id, self.n = obj["body"].get("run_id"), obj["body"]["n"]

    def complete(self) -> bool:
        """Every sample of every per-sample stream has come (n from the start)."""
        with self.lock:
            return self.n is not None and all(len(self.ks.get(s, ())) == self.n
                                              for s in ("uplink", "truth", "link", "cloud", "twin"))

    def summary(self) -> dict:
        streams = {s: {"messages": len(v), "distinct_k": len(self.ks.get(s, ())),
                       "k_range": [min(self.ks[s]), max(self.ks[s])] if self.ks.get(s) else None,
                       "sha256": hashlib.sha256(b"\n".join(sorted(v))).hexdigest()}
                   for s, v in self.payloads.items()}
        run_ok = (self.start_run_id is not None and len(self.run_ids) == 1
                  and next(iter(self.run_ids)).startswith(self.start_run_id))
        return {"streams": streams, "errors": self.errors, "crc_checked": self.crcs, "run_id_matches_start": run_ok,
                "imported": sorted(m for m in ("twinsync", "msgspec") if m in sys.modules)}


def main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("endpoint")
    p.add_argument("prefix", help="NAMESPACE/PLANT")
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--secret", default=None, help="the run secret (64 hex digits): check every MAC")
    a = p.parse_args(argv)
    secret = bytes.fromhex(open(a.secret).read().strip()) if a.secret else None
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    run = Run(a.prefix, secret)
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"{a.prefix}/**", run.on_sample)
        print("ready", flush=True)
        finished = run.done.wait(a.timeout)
        deadline = time.monotonic() + 5.0  # done is the evaluator's: another stream's last message may trail it
        while finished and not run.complete() and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    with run.lock:
        print(json.dumps({"finished": finished, **run.summary()}), flush=True)
    return 0 if finished and not run.errors else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
