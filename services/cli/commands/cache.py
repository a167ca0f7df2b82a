"""The model cache (``twinsync.studies.model_cache``): identified models, noise fits and bounds, kept by a hash of what
determines them in ``$TWINSYNC_CACHE`` (else ``$XDG_CACHE_HOME/twinsync``, else ``~/.cache/twinsync``).

It is bounded: at most ``$TWINSYNC_CACHE_MAX_MB`` MB (default ``twinsync.config.CACHE_MAX_MB``), the least recently
used entries pruned first each time one is added. ``twinsync cache`` shows the folder, its entries and the bound;
``--prune`` prunes it to the bound now, ``--clear`` removes every entry (each is computed again when next needed).
Safe while other runs use the cache: one process prunes at a time, and a run never reads half an entry.
"""

from __future__ import annotations

import argparse

from twinsync.services.cli import args as ca


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--prune", action="store_true", help="remove the least recently used entries beyond the bound")
    g.add_argument("--clear", action="store_true", help="remove every entry")
    p.add_argument("--json", action="store_true", help="print the cache's state as JSON")


def run(args: argparse.Namespace) -> int:
    from twinsync.diagnostics.bytecode import cache_dir
    from twinsync.studies.model_cache import KINDS, entries, max_bytes, prune

    try:
        limit = max_bytes()
    except ValueError as exc:
        raise ca.UsageError(str(exc)) from None
    root = cache_dir()
    removed = None
    if args.prune or args.clear:
        done = prune(root, 0 if args.clear else limit)
        if done.skipped:
            raise ca.UsageError(f"another process is pruning the cache {root}; try again")
        removed = len(done.removed)
    found = entries(root)
    per_kind = {k: [e for e in found if e.path.parent.name == k] for k in KINDS}
    state = {"folder": str(root), "max_bytes": limit, "bytes": sum(e.size for e in found), "entries": len(found),
             "per_kind": {k: {"entries": len(v), "bytes": sum(e.size for e in v)} for k, v in per_kind.items()}}
    if removed is not None:
        state["removed"] = removed
    if args.json:
        ca.print_json(state)
        return 0
    if removed is not None:
        print(f"removed {removed} file(s)")
    print(f"cache {root}: {state['entries']} entries, {state['bytes'] / 1e6:.2f} MB of at most {limit / 1e6:g} MB "
          "($TWINSYNC_CACHE_MAX_MB; least recently used pruned first)")
    for k, v in state["per_kind"].items():
        print(f"  {k:<7} {v['entries']:>5} entries  {v['bytes'] / 1e6:8.2f} MB")
    return 0
