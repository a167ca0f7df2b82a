"""Packaging: an extra that is not installed is one line naming it (exit 2, nothing started), and a wheel installed
without the checkout (non-editable) runs the commands from any folder with its package data."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import TypeVar

import pytest

import twinsync
from tests.system import one_line_error
from twinsync.errors import MissingExtra, TwinsyncError
from twinsync.sysid.model import IdentifiedModel

ROOT = Path(__file__).parent.parent


def without(module: str, argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """The ``twinsync`` command run with ``module`` unimportable (as if its extra were not installed)."""
    code = (f"import sys; sys.modules[{module!r}] = None; from twinsync.services.cli.main import main; "
            f"sys.exit(main({argv!r}))")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=cwd)


@pytest.mark.parametrize("module,argv,extra,what", [
    ("dask", ["sweep", "--out", "sweep"], "sweep", "dask.distributed"),
    ("websockets", ["up", "--live", "--clock", "lockstep", "--duration", "1"], "live", "websockets"),
    ("websockets", ["up", "--fleet", "2", "--live", "--clock", "lockstep", "--duration", "1"], "live", "websockets"),
], ids=["sweep", "up-live", "fleet-live"])
def test_a_missing_extra_is_one_line_naming_it_before_anything_starts(tmp_path, module, argv, extra, what):
    r = without(module, argv, tmp_path)
    line = one_line_error(r, f"[{extra}]", what, f"pip install 'twinsync[{extra}]'")
    assert line.startswith(f"error: twinsync {argv[0]}")
    assert not list(tmp_path.iterdir())  # no log folder, no sweep folder: nothing made, nothing started


def test_the_control_method_names_its_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)
    model = IdentifiedModel(Ts=0.01, a=(-2.0, 1.0), b=(1e-5, 1e-5), c=(-1.0, 0.2), noise_var=1e-3)
    with pytest.raises(MissingExtra, match=r"to_statespace needs the \[control\] extra") as exc:
        model.to_statespace()
    assert isinstance(exc.value, TwinsyncError) and isinstance(exc.value, ImportError)


def _build_isolated() -> bool:
    """Whether the wheel must be built in pip's isolated environment (this one cannot build it by itself)."""
    try:
        import setuptools
    except ImportError:
        return True
    major, minor = (int(x) for x in setuptools.__version__.split(".")[:2])
    return (major, minor) < (70, 1) and importlib.util.find_spec("wheel") is None  # (bdist_wheel: 70.1 or wheel)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """twinsync's wheel, built from a copy of the sources (the checkout gets no build folder)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("common", "services"):  # (common/twinsync/services stays the link to ../../services)
        shutil.copytree(ROOT / name, src / name, symlinks=True, ignore=ignore)
    isolation = [] if _build_isolated() else ["--no-build-isolation"]
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q", str(src), "-w",
                        str(tmp / "dist")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (path,) = (tmp / "dist").glob("twinsync-*.whl")
    return path


@pytest.fixture(scope="module")
def site(wheel, tmp_path_factory) -> Path:
    """The wheel installed on its own into a folder (no checkout, no editable mapping)."""
    target = tmp_path_factory.mktemp("site")
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                        str(wheel)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return target


def test_the_wheel_holds_the_services_and_the_package_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("twinsync/services/single/plant.py", "twinsync/services/single/evaluator.py",
                 "twinsync/services/fleet/shard.py", "twinsync/services/runtime/launcher.py",
                 "twinsync/services/cli/main.py", "twinsync/services/cli/commands/up.py",
                 "twinsync/transport/make-certs.sh", "twinsync/link/profiles/wifi-bursty.toml"):
        assert name in names, name
    profiles = {p.name for p in (ROOT / "common/twinsync/link/profiles").glob("*.toml")}
    assert {n.rpartition("/")[2] for n in names if n.startswith("twinsync/link/profiles/")} == profiles
    assert not any(n.startswith(("common/", "services/", "tests/")) for n in names)


def test_the_core_requires_no_extra_and_each_extra_brings_its_part(wheel):
    (meta,) = (n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".dist-info/METADATA"))
    requires = [line.partition(":")[2].strip() for line in zipfile.ZipFile(wheel).read(meta).decode().splitlines()
                if line.startswith("Requires-Dist:")]
    core = [r for r in requires if "extra ==" not in r]
    assert not [r for r in core if r.startswith(("dask", "foxglove", "control", "filterpy"))], core
    spec = {re.split(r"[<>=!~ ]", r, maxsplit=1)[0]: r for r in core}
    assert {"mcap", "zstandard", "lz4"} <= set(spec) and {"<1.7", ">=1.6"} <= set(spec["mcap"][4:].split(",")), core
    for extra, part in [("sweep", "dask[distributed]"), ("live", "websockets"), ("control", "control"),
                        ("dev", "filterpy")]:
        assert any(r.startswith(part) and f'extra == "{extra}"' in r for r in requires), (extra, requires)
    assert any('extra == "all"' in r for r in requires)


def installed(site: Path, cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python *args`` run from ``cwd`` with only the installed wheel on the path (not the checkout)."""
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)


def test_the_installed_wheel_runs_from_any_folder(site, tmp_path):
    code = ("import twinsync, twinsync.services, twinsync.link.netem as n, twinsync.transport.deploy as d; "
            "from pathlib import Path; print(twinsync.__file__); print(twinsync.services.__file__); "
            "print(n.PROFILE_DIR); print(Path(d.__file__).with_name('make-certs.sh'))")
    r = installed(site, tmp_path, "-c", code)
    assert r.returncode == 0, r.stderr
    package, services, profiles, certs = (Path(line) for line in r.stdout.splitlines())
    for path in (package, services, profiles, certs):
        assert path.resolve().is_relative_to(site.resolve()), path
    assert (profiles / "wifi-bursty.toml").is_file() and (profiles / "paper.toml").is_file()
    assert certs.is_file()  # (run as `bash make-certs.sh DIR`)

    r = installed(site, tmp_path, "-m", "twinsync.services.cli.main", "config", "show", "--net", "wifi-bursty")
    assert r.returncode == 0, r.stderr
    assert 'profile = "wifi-bursty"' in r.stdout  # the profile read from the installed package data

    log = tmp_path / "x.mcap"
    r = installed(site, tmp_path, "-m", "twinsync.services.cli.main", "up", "--clock", "lockstep", "--duration", "1",
                  "--log", str(log))
    assert r.returncode == 0, r.stdout + r.stderr
    assert log.is_file()


# ---- public faces: one root for the errors, __all__ on every public module ---------------------------------------
def _modules(prefix: str = "twinsync") -> list[str]:
    import pkgutil

    import twinsync

    return [prefix] + sorted(m.name for m in pkgutil.walk_packages(twinsync.__path__, f"{prefix}."))


def test_every_error_of_twinsync_is_a_twinsync_error_and_keeps_its_builtin_base():
    import importlib

    import twinsync.errors as e
    from twinsync.services.runtime.shell import Shutdown
    from twinsync.sysid.armax import IdentificationError

    kinds = set()
    for name in _modules():
        mod = importlib.import_module(name)
        kinds |= {v for v in vars(mod).values()
                  if isinstance(v, type) and issubclass(v, BaseException) and v.__module__.startswith("twinsync")
                  and not issubclass(v, Warning)}
    assert kinds - {Shutdown} and all(issubclass(k, e.TwinsyncError) for k in kinds - {Shutdown}), kinds
    assert issubclass(e.UncertainModelWarning, e.TwinsyncWarning)  # the warnings have a root of their own
    assert not issubclass(Shutdown, e.TwinsyncError)  # a signal, not an error: `except TwinsyncError` never takes it
    for kind, base in [(e.ConfigError, ValueError), (e.NetemError, e.ConfigError), (e.WireError, ValueError),
                       (e.LogError, ValueError), (IdentificationError, ValueError), (e.MissingServices, RuntimeError),
                       (e.MissingExtra, ImportError)]:
        assert issubclass(kind, base), kind
    assert twinsync.TwinsyncError is e.TwinsyncError and twinsync.ConfigError is e.ConfigError


def test_every_public_module_names_its_public_face():
    import importlib

    for name in _modules():
        if name.startswith("twinsync.services") or name.rpartition(".")[2].startswith("_"):
            continue  # (the services are programs, not an API)
        mod = importlib.import_module(name)
        public = [k for k, v in vars(mod).items()  # (its classes and functions; a TypeVar is no export)
                  if not k.startswith("_") and getattr(v, "__module__", None) == name and not isinstance(v, TypeVar)]
        if not public and not hasattr(mod, "__all__"):
            continue  # a package's docstring alone
        assert isinstance(getattr(mod, "__all__", None), list), f"{name} has no __all__"
        assert not [k for k in mod.__all__ if not hasattr(mod, k)], name
        missing = [k for k in public if k not in mod.__all__]
        assert not missing, f"{name}.__all__ lacks {missing}"
