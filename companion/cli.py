"""`companion` command line. Each subcommand lives in companion/commands/<name>.py and defines
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches (imports lazily so
that `companion --help` is fast and a missing optional extra only breaks its own command)."""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS = {
    "demo": ("companion.commands.demo", "fly a vision-only mission in the SITL world (main job)"),
    "replay": ("companion.commands.replay", "run the VO over a flight folder and evaluate it"),
    "render": ("companion.commands.render", "render a scripted flight folder over a terrain"),
    "run": ("companion.commands.run", "the on-board service: frames + MAVLink in, position out"),
    "check-config": ("companion.commands.check_config", "validate a TOML config, print the effective one"),
    "bench": ("companion.commands.bench", "benchmarks: rectify, surf, pipeline, service"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="companion", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_usage(sys.stderr)
            print(f"companion: unknown command {argv[0]!r}; choose one of: {', '.join(COMMANDS)}",
                  file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name = argv[0]
    modname, help_ = COMMANDS[name]
    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name and not e.name.startswith("companion"):
            print(f"companion {name}: needs the Python package {e.name!r}; install the extra: "
                  f"pip install 'companion[sim]'", file=sys.stderr)
            return 2
        raise
    p = argparse.ArgumentParser(prog=f"companion {name}", description=help_)
    mod.add_arguments(p)
    args = p.parse_args(argv[1:])
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        print(f"companion {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
