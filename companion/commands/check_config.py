"""companion check-config FILE: validate a TOML config and print the effective one."""
from __future__ import annotations

import sys

from companion.config import ConfigError, load_config


def add_arguments(p):
    p.add_argument("file", nargs="?", help="TOML config file (omit to print the defaults)")
    p.add_argument("--no-docs", action="store_true", help="omit the comment on each key")


def run(args) -> int:
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    sys.stdout.write(cfg.to_toml(with_docs=not args.no_docs))
    return 0
