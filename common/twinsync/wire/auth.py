"""Message authentication: every message of a run carries, in its Zenoh attachment, the run's id and a MAC made with
the run's secret, so that a receiver refuses what no service of the run sent before anything else looks at it.

The run secret is :data:`SECRET_BYTES` random bytes in a file of their own (:func:`write_secret`: 64 hex digits on
one line, mode 0600), which only the run's services read: ``twinsync up`` writes one for each run beside the run's
configuration (in its private temporary folder); a deployment keeps one beside its certificates. The run id is
derived from the secret (:func:`run_id_of`: 8 bytes of keyed BLAKE2b, shown as 16 hex digits), so each secret is its
own run.

The attachment of a put (or of a query, or a reply) is :data:`ATTACHMENT_BYTES` bytes: the run id
(:data:`RUN_ID_BYTES`), then the tag (:data:`TAG_BYTES`): BLAKE2b keyed with the secret, 16-byte digest, over the
key expression's length (4 bytes, big-endian), the key expression (UTF-8), the run id and the payload. A lockstep
batch is one put and carries one tag. The payloads are the messages as they are (the MCAP log holds them
unchanged).

A receiver's verdict (:meth:`RunAuth.check`): ``other-run`` for an attachment whose run id is not this run's (an
earlier run's messages replayed into this one: its id is another); ``bad-mac`` for no attachment, one of another
size, or a tag that the run's secret does not give (a forgery, or a message altered on the way).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from twinsync.errors import SecretError
from twinsync.limits import Refusal

SECRET_BYTES = 32  # bytes of a run secret
RUN_ID_BYTES = 8  # bytes of a run id (derived from the secret)
TAG_BYTES = 16  # bytes of a MAC
ATTACHMENT_BYTES = RUN_ID_BYTES + TAG_BYTES
MAX_SECRET_FILE = 4096  # bytes: a secret file is 64 hex digits and a newline; anything longer is not one
_CACHED_KEYS = 1024  # key expressions whose prepared hash state is kept (a run has a few dozen; forged ones vary)
_RUN_ID_PERSON = b"twinsync-run-id"


def new_secret() -> bytes:
    """A fresh run secret (:data:`SECRET_BYTES` from the operating system's random source)."""
    return secrets.token_bytes(SECRET_BYTES)


def write_secret(path: str | os.PathLike, secret: bytes | None = None) -> Path:
    """Write ``secret`` (default: a new one) to ``path`` as 64 hex digits and a newline, created with mode 0600 (an
    existing file is never replaced: FileExistsError); the path."""
    path = Path(path)
    secret = new_secret() if secret is None else secret
    if len(secret) != SECRET_BYTES:
        raise ValueError(f"a run secret is {SECRET_BYTES} bytes, not {len(secret)}")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secret.hex() + "\n")
    return path


def read_secret(path: str | os.PathLike) -> bytes:
    """The run secret in ``path``; SecretError (one line naming the file) if it is missing, unreadable, not a
    regular file, readable or writable by anyone but its owner, or not 64 hex digits."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise SecretError(f"the run secret {path} does not exist") from None
    except OSError as exc:
        raise SecretError(f"cannot read the run secret {path} ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SecretError(f"the run secret {path} is not a regular file")
        if st.st_mode & 0o077:
            raise SecretError(f"the run secret {path} is open to others (mode {stat.S_IMODE(st.st_mode):04o}); "
                              f"it must be readable by its owner only: chmod 600 {path}")
        data = os.read(fd, MAX_SECRET_FILE + 1)
    except OSError as exc:
        raise SecretError(f"cannot read the run secret {path} ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    text = data.strip() if len(data) <= MAX_SECRET_FILE else b""
    try:
        secret = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        secret = b""
    if len(secret) != SECRET_BYTES:
        raise SecretError(f"the run secret {path} is not {2 * SECRET_BYTES} hex digits (make one with "
                          "`twinsync secret FILE`)")
    return secret


def run_id_of(secret: bytes) -> bytes:
    """The run id of a secret (:data:`RUN_ID_BYTES`; one-way: it names the run, it gives nothing of the secret)."""
    return hashlib.blake2b(secret, digest_size=RUN_ID_BYTES, person=_RUN_ID_PERSON).digest()


class RunAuth:
    """A run's message authentication: the tag of a message (:meth:`tag`) and the verdict on one received
    (:meth:`check`), both per key expression from a prepared hash state (the key's header hashed once)."""

    def __init__(self, secret: bytes) -> None:
        if len(secret) != SECRET_BYTES:
            raise ValueError(f"a run secret is {SECRET_BYTES} bytes, not {len(secret)}")
        self.run = run_id_of(secret)
        self._keyed = hashlib.blake2b(key=secret, digest_size=TAG_BYTES)
        self._states: dict[str, object] = {}  # key expression -> hash state after its header and the run id

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> RunAuth:
        """The run of the secret in ``path`` (SecretError: :func:`read_secret`)."""
        return cls(read_secret(path))

    @property
    def run_id(self) -> str:
        """The run id as 16 hex digits."""
        return self.run.hex()

    def _state(self, key: str):
        """The hash state after ``key``'s header and the run id (kept for the first :data:`_CACHED_KEYS` keys)."""
        state = self._states.get(key)
        if state is None:
            state = self._keyed.copy()
            k = key.encode()
            state.update(len(k).to_bytes(4, "big") + k + self.run)
            if len(self._states) < _CACHED_KEYS:
                self._states[key] = state
        return state

    def tag(self, key: str, payload: bytes) -> bytes:
        """The attachment of ``payload`` put on ``key``: the run id and the MAC (:data:`ATTACHMENT_BYTES`)."""
        h = self._state(key).copy()
        h.update(payload)
        return self.run + h.digest()

    def signer(self, key: str):
        """``tag`` for one key expression (the publisher's), as a one-argument function of the payload."""
        state, run = self._state(key), self.run

        def sign(payload: bytes) -> bytes:
            h = state.copy()
            h.update(payload)
            return run + h.digest()

        return sign

    def check(self, key: str, payload: bytes, attachment: bytes | None) -> Refusal | None:
        """None if ``attachment`` is this run's MAC of ``payload`` on ``key``; else the refusal (``other-run``,
        ``bad-mac``)."""
        if attachment is None or len(attachment) != ATTACHMENT_BYTES:
            what = "no attachment" if attachment is None else f"an attachment of {len(attachment)} bytes"
            return Refusal("bad-mac", f"a message with {what}, not the run's MAC")
        run = attachment[:RUN_ID_BYTES]
        if run != self.run:
            return Refusal("other-run", f"a message of run {run.hex()}, not of this run {self.run_id}")
        h = self._state(key).copy()
        h.update(payload)
        if not hmac.compare_digest(h.digest(), attachment[RUN_ID_BYTES:]):
            return Refusal("bad-mac", "a message whose MAC is not the run's (forged or altered)")
        return None


__all__ = ["ATTACHMENT_BYTES", "MAX_SECRET_FILE", "RUN_ID_BYTES", "RunAuth", "SECRET_BYTES", "SecretError", "TAG_BYTES",
           "new_secret", "read_secret", "run_id_of", "write_secret"]
