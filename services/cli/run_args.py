"""The run configuration on the command line, shared by the commands and the services.

``--config FILE`` (TOML) first, then ``--scenario NAME|FILE``, then ``--net NAME|FILE`` (a netem profile) and
``--net-set "loss=10% jitter=5ms"`` (netem fields, with units), then the named flags (``--seed``, ``--delay`` ...;
with a netem link ``--delay`` and ``--loss`` set the profile's), then each ``--set KEY=VALUE``; every flag
defaults to "not given" so that the defaults stay in :mod:`twinsync.config` alone. ``config_from_args`` raises
:class:`~twinsync.config.ConfigError` naming the key.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from functools import reduce
from pathlib import Path

from twinsync.config import CLOCKS, ConfigError, RunConfig, load_config, parse_assignment

#: named flag -> (dotted key, help); each is optional on a command that lists it. ``{}`` in a help is the key's
#: default in the configuration (twin.arch: the architectures), filled in when a parser is made (:func:`_help`).
NAMED = {
    "seed": ("seed", "run seed (default {})"),
    "clock": ("clock", "realtime (wall-clock Ts) or lockstep (virtual time, deterministic, as fast as possible)"),
    "arch": ("twin.arch", "twin architecture: {}"),
    "duration": ("scenario.duration_s", "scenario duration, s"),
    "delay": ("network.delay_s", "uplink one-way delay, s (default {:.3f})"),
    "loss": ("network.loss", "uplink loss probability in [0, 1) (default {:g})"),
    "namespace": ("namespace", "key prefix of every Zenoh key (default {})"),
    "plant": ("plant_id", "plant instance id (default {})"),
}
def _loss(text: str) -> float:
    """--loss: a probability (0.1) or a percentage (10%), read as ``net set loss=`` reads it."""
    from twinsync.link.netem import parse_probability

    return parse_probability(text)


FLAG_TYPES = {"seed": int, "duration": float, "delay": float, "loss": _loss}


def add_config_arguments(p: argparse.ArgumentParser, named: tuple[str, ...] = tuple(NAMED),
                         scenario: bool = True) -> None:
    """``--config``, ``--set`` and the ``named`` flags (all optional, default: the configuration's)."""
    g = p.add_argument_group("run configuration (defaults: twinsync config show)")
    g.add_argument("--config", metavar="FILE", default=None,
                   help="run configuration TOML (e.g. configs/beam-2m.toml); flags override single fields")
    g.add_argument("--set", dest="set_keys", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key, e.g. --set plant.L=2.0 --set twin.arch=III (repeatable)")
    if scenario:
        g.add_argument("--scenario", default=None, metavar="NAME|FILE",
                       help="built-in scenario (paper, identify) or a scenario TOML file")
    g.add_argument("--net", default=None, metavar="NAME|FILE",
                   help="uplink netem profile: built in (paper, wifi-bursty, cellular, congested, outage, "
                        "flapping; configs/net/) or a profile TOML file [network.netem]")
    g.add_argument("--net-set", dest="net_set", action="append", default=[], metavar="FIELD=VALUE ...",
                   help='change netem fields of the uplink, with units: --net-set "loss=10%% jitter=5ms" '
                        "(repeatable; a bernoulli link becomes the netem profile of its delay and loss)")
    for name in named:
        key, text = NAMED[name]
        kw = {"choices": CLOCKS} if name == "clock" else {}
        g.add_argument(f"--{name}", dest=f"cfg_{name}", default=None, metavar=None if kw else name.upper(),
                       help=f"{_help(key, text)} [{key}]", **kw)


def _help(key: str, text: str) -> str:
    """A named flag's help with its ``{}`` filled in: the default of ``key`` in :class:`~twinsync.config.RunConfig`,
    or for ``twin.arch`` the architectures and their numerals (twinsync.twins.names)."""
    if "{}" not in text and "{:" not in text:
        return text
    if key == "twin.arch":
        from twinsync.twins.names import ARCHITECTURES, NUMERALS

        return text.format(f"{', '.join(ARCHITECTURES)} (or {', '.join(NUMERALS)})")
    return text.format(reduce(getattr, key.split("."), RunConfig()))


def config_from_args(args: argparse.Namespace, base: RunConfig | None = None) -> RunConfig:
    """The resolved configuration: ``base`` (or the defaults), the file, the scenario, the named flags, --set."""
    path = getattr(args, "config", None)
    cfg = load_config(path) if path is not None or base is None else base
    name_or_file = getattr(args, "scenario", None)
    if name_or_file is not None:
        from twinsync.plant.scenario import load_scenario

        cfg = replace(cfg, scenario=load_scenario(name_or_file))
    cfg = _network(cfg, getattr(args, "net", None), getattr(args, "net_set", []))
    over: dict = {}
    for name, (key, _) in NAMED.items():
        text = getattr(args, f"cfg_{name}", None)
        if text is None:
            continue
        conv = FLAG_TYPES.get(name, str)
        if cfg.network.model == "netem" and key in _NETEM_KEYS:
            key = _NETEM_KEYS[key]
        try:
            over[key] = conv(text)
        except ValueError:
            what = {int: "a whole number", _loss: "a probability (0.1) or a percentage (10%)"}.get(conv, "a number")
            raise ConfigError(key, f"--{name} must be {what} (got {text!r})") from None
    flags = {(_NETEM_KEYS.get(NAMED[name][0], NAMED[name][0]) if cfg.network.model == "netem" else NAMED[name][0]):
             name for name in NAMED if getattr(args, f"cfg_{name}", None) is not None}
    for item in getattr(args, "set_keys", []):
        key, value = parse_assignment(item)
        over[key] = value
        flags.pop(key, None)
    try:
        return cfg.with_overrides(over) if over else cfg
    except ConfigError as exc:  # name the flag that set the key
        flag = flags.get(exc.key)
        raise (ConfigError(f"--{flag} ({exc.key})", exc.problem) if flag else exc) from None


#: with a netem link, the named flags --delay and --loss set the profile's fields
_NETEM_KEYS = {"network.delay_s": "network.netem.delay_s", "network.loss": "network.netem.loss"}


def _network(cfg: RunConfig, net: str | None, net_set: list[str]) -> RunConfig:
    """``--net`` (a profile loaded afresh) and ``--net-set`` (netem fields with units) applied to ``cfg``."""
    if net is not None:
        cfg = cfg.with_network_profile(net)
    if not net_set:
        return cfg
    from twinsync.link.netem import parse_assignments

    try:
        changes = parse_assignments(" ".join(net_set).split())
    except ConfigError as exc:
        raise ConfigError(f"--net-set {exc.key}".strip(), exc.problem) from None
    link = cfg.network.link()
    try:
        netem = link.replace(**changes)
    except ConfigError as exc:
        raise ConfigError(f"--net-set {exc.key}".strip(), exc.problem) from None
    return replace(cfg, network=replace(cfg.network, model="netem", netem=netem))


def resolved(path: Path, what: str) -> Path:
    """``path`` as the system will reach it: absolute, symbolic links and ``..`` resolved (``dir/nosuchdir/../x``
    is ``dir/x``); ValueError (one line) if it, or a folder on the way, is a symbolic link to nothing (a write
    through it would create a file elsewhere)."""
    parts = Path(os.path.abspath(path)).parts
    for i in range(1, len(parts) + 1):
        step = os.path.join(*parts[:i])
        if os.path.islink(step) and not os.path.exists(step):
            raise ValueError(f"the {what} {path} is {'' if i == len(parts) else 'under '}a symbolic link to nothing "
                             f"({step} -> {os.readlink(step)}); give another path")
    return Path(os.path.realpath(path))


def as_named(path: Path, real: Path) -> Path:
    """``path`` if it names the file ``real`` (its :func:`resolved` form) plainly -- no symbolic link, no ``..`` --
    so that what is shown is what was given; else ``real``."""
    return path if real == Path(os.path.abspath(path)) and ".." not in Path(path).parts else real


def output_file(path: Path, what: str, *, force: bool = False, inputs: tuple[Path, ...] = (),
                segments: bool = False, make_folder: bool = True) -> Path:
    """Where a command writes the file ``path`` (:func:`resolved`), checked before anything is written or started:
    ValueError (one line) if it is a folder, one of ``inputs`` (a command's input is never its output, ``force`` or
    not), or an existing file without ``force`` (``segments``: a log whose segments exist counts as existing); its
    folder is made (``make_folder``; else it must exist) and a probe left nowhere. Returned: the file to write
    (with ``force``, the caller replaces what is there), as given if that names it plainly (no symbolic link, no
    ``..``), else resolved."""
    real = resolved(path, what)
    shown = str(path) if as_named(path, real) == path else f"{path} (that is {real})"
    for inp in inputs:
        if real == Path(os.path.realpath(inp)) or (real.exists() and Path(inp).exists() and real.samefile(inp)):
            raise ValueError(f"the {what} {shown} is the input {inp}: a command never writes over its input")
    if real.is_dir():
        raise ValueError(f"the {what} {shown} is a folder; give a file")
    if not force:
        from twinsync.logs.segment_paths import segments_of

        if real.exists() or (segments and len(segments_of(real)) > 1):
            raise ValueError(f"the {what} {shown} exists: it is never overwritten; give another path, or --force "
                             "to replace it")
    writable_file(real, what, make_folder)
    return as_named(path, real)


def _not_a_folder(path: Path) -> Path | None:
    """The nearest existing one of ``path`` and its parents if it is not a folder (a file in the way), else None."""
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


def writable_file(path: Path, what: str, make_folder: bool = True) -> Path:
    """``path`` if a file can be created there (its folder is made, unless not ``make_folder``; a probe left
    nowhere); ValueError otherwise."""
    existed = path.exists()
    try:
        if path.is_dir():
            raise IsADirectoryError(21, "is a folder")
        if (block := _not_a_folder(path.parent)) is not None:
            raise ValueError(f"cannot write the {what} {path}: {block} is a file, not a folder")
        if make_folder:
            path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab"):
            pass
        if not existed:
            path.unlink()
    except OSError as exc:
        raise ValueError(f"cannot write the {what} {path} ({exc.strerror or exc})") from None
    return path


def writable_dir(path: Path, what: str) -> Path:
    """``path`` as a folder that files can be written into (made if missing, where :func:`resolved` puts it);
    ValueError otherwise. Returned as given, or resolved if it holds a ``..`` (which only the resolved path
    reaches)."""
    real = resolved(path, what)
    if (block := _not_a_folder(real)) is not None:
        raise ValueError(f"the {what} {path} cannot be a folder: {block} is a file" + (
            "" if block == real else ", not a folder"))
    try:
        real.mkdir(parents=True, exist_ok=True)
        probe = real / ".twinsync-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"cannot write into the {what} {path} ({exc.strerror or exc})") from None
    return real if ".." in Path(path).parts else path
