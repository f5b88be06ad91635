"""``livepose plugins``: what is installed, and what each plugin provides."""

from __future__ import annotations

import argparse
import json

from livepose.core import plugins as registry


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="livepose plugins", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print one JSON list instead of a table")
    args = parser.parse_args(argv)
    rows = registry.plugin_table()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    kinds = ("methods", "datasets", "posestreams", "strategies")
    for row in rows:
        print(f"{row['name']} {row['version']}")
        for kind in kinds:
            if row[kind]:
                print(f"    {kind:<12} {', '.join(row[kind])}")
        if not any(row[k] for k in kinds):
            print("    (registers nothing)")
    print()
    for kind, label in (("method", "methods"), ("dataset", "datasets")):
        reg = registry.registry(kind)
        print(f"{label}:")
        for name in sorted(reg):
            spec = reg[name].spec
            extra = f" [de-integration: {spec.deintegration}]" if kind == "method" else ""
            print(f"  {name:<14} {spec.description}{extra}  ({reg[name].plugin})")
    return 0
