"""What the OPC UA server and the edge share: the served variables' node ids, their EngineeringUnits, security
(Basic256Sha256 sign-and-encrypt) and self-signed application certificates (asyncua's crypto helpers)."""

from __future__ import annotations

import datetime as dt
import logging
from pathlib import Path

from asyncua import ua

from twinsync.edge.opcua import SIGNALS, UNIT_NS_URI, UNITS, unit_id

NAMESPACE_URI = "urn:twinsync:plant"
APP_URI = "urn:twinsync:{role}"  # the application URI in a certificate and in the client's / server's description
#: the simulated plant's variables: the signals (SIGNALS, in their units), the sample index and the run's state
VARIABLES = (*SIGNALS, "k", "state")


EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


def ua_time(ns: int) -> dt.datetime:
    """A Unix ns time as the datetime asyncua writes (µs resolution, UTC)."""
    return EPOCH + dt.timedelta(microseconds=ns // 1000)


def unix_ns(when: dt.datetime | None) -> int | None:
    """An OPC UA DateTime (asyncua's datetime; naive ones are UTC) as Unix ns."""
    if when is None:
        return None
    when = when if when.tzinfo else when.replace(tzinfo=dt.UTC)
    return (when - EPOCH) // dt.timedelta(microseconds=1) * 1000


def node_id(name: str, ns: int = 2) -> str:
    """The served variable ``name``'s node id, e.g. ``ns=2;s=twinsync.u``."""
    return f"ns={ns};s=twinsync.{name}"


def eu_information(code: str) -> ua.EUInformation:
    """The EUInformation of a UNECE code (``MTR``: metre)."""
    return ua.EUInformation(NamespaceUri=UNIT_NS_URI, UnitId=unit_id(code), DisplayName=ua.LocalizedText(UNITS[code]),
                            Description=ua.LocalizedText(UNITS[code]))


def quiet() -> None:
    """asyncua's own log lines (its reconnect attempts and their tracebacks) off: the services say what matters."""
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)


def make_certificate(folder: Path, role: str, hosts: list[str]) -> tuple[Path, Path]:
    """A self-signed OPC UA application certificate for ``role`` (``plant-opcua``: a server, ``edge``: a client) in
    ``folder``: ``<role>.der`` and its key ``<role>-key.pem`` (mode 0600); returns their paths."""
    import ipaddress

    from asyncua.crypto.cert_gen import (
        dump_private_key_as_pem,
        generate_private_key,
        generate_self_signed_app_certificate,
    )
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = generate_private_key()
    names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(APP_URI.format(role=role))]
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    use = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = generate_self_signed_app_certificate(key, f"twinsync {role}", {}, names, use, days=3650)
    cert_path, key_path = folder / f"{role}.der", folder / f"{role}-key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    key_path.touch(mode=0o600)
    key_path.write_bytes(dump_private_key_as_pem(key))
    return cert_path, key_path


def der_of(path: str | Path) -> bytes:
    """A certificate file's DER bytes (a .der file as it is, a .pem one converted)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    data = Path(path).read_bytes()
    if data.lstrip().startswith(b"-----BEGIN"):
        return x509.load_pem_x509_certificate(data).public_bytes(serialization.Encoding.DER)
    x509.load_der_x509_certificate(data)  # (refused here if it is not one)
    return data
