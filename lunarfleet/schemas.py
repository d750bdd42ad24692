"""`lunarfleet schemas`: the wire's JSON Schemas, one file per message kind, for writing a
client or a policy server in another language (docs/policies.md).

    lunarfleet schemas --out docs/schemas policy_info policy_reset policy_act policy_reply
    lunarfleet schemas act                     # one kind, to stdout
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from radio.lifecycle import add_subcommand, main_of
from radio.wire import KINDS, json_schema


def run(args: argparse.Namespace) -> int:
    kinds = args.kinds or list(KINDS)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise SystemExit(f"lunarfleet schemas: unknown kinds {unknown}: the wire's kinds are {list(KINDS)}")
    if args.out is None:
        json.dump({k: json_schema(k) for k in kinds} if len(kinds) > 1 else json_schema(kinds[0]), sys.stdout, indent=2)
        print()
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for k in kinds:
        (args.out / f"{k}.schema.json").write_text(json.dumps(json_schema(k), indent=2) + "\n")
    print(f"{len(kinds)} schemas in {args.out}")
    return 0


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("kinds", nargs="*", metavar="KIND", help=f"message kinds (default: all: {', '.join(KINDS)})")
    p.add_argument("--out", type=Path, help="write KIND.schema.json files here instead of printing")
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "schemas", "print or write the wire's JSON Schemas (one per message kind)", __doc__,
                   configure_parser)


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m lunarfleet.schemas", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
