"""Check that a command's JSON after a change is the JSON before it plus new keys only: every key of the before
JSON is in the after JSON, in the same order among themselves, with the same value (lists: the same length,
compared item by item). Prints the added key paths; exit 1 on any other difference.

    python bench/json_added_keys.py before.json after.json
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any


def compare(before: Any, after: Any, path: str, added: list[str], changed: list[str]) -> None:
    """Append to ``added`` the paths only ``after`` has, to ``changed`` those whose value or order differ."""
    if isinstance(before, dict) and isinstance(after, dict):
        kept = [k for k in after if k in before]
        if kept != list(before):
            changed.append(f"{path}: keys {list(before)} -> {kept}")
        added += [f"{path}.{k}" for k in after if k not in before]
        for k in kept:
            compare(before[k], after[k], f"{path}.{k}", added, changed)
    elif isinstance(before, list) and isinstance(after, list) and len(before) == len(after):
        for i, (b, a) in enumerate(zip(before, after, strict=True)):
            compare(b, a, f"{path}[{i}]", added, changed)
    elif before != after or type(before) is not type(after):
        changed.append(f"{path}: {before!r} -> {after!r}")


def main(argv: list[str]) -> int:
    before, after = (json.load(open(p)) for p in argv[1:3])
    added: list[str] = []
    changed: list[str] = []
    compare(before, after, "$", added, changed)
    unique = sorted({re.sub(r"\[\d+\]", "[]", p) for p in added})
    print(f"{len(added)} added key paths ({len(unique)} distinct):", *unique, sep="\n  ")
    if changed:
        print(f"{len(changed)} CHANGED:", *changed[:20], sep="\n  ")
        return 1
    print("before == after minus the added keys")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
