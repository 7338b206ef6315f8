"""The trfcd command line: thin over the library.

``trfcd [--channel vcan0 ...]`` runs the daemon; ``trfcd replay|demo|evaluate|bench|train`` are subcommands.
Each subcommand lives in its own module that exposes ``add_arguments(parser)`` and ``run(args) -> int``; they are
imported only when chosen, so the daemon never imports torch or matplotlib.
A TrfcdError (bad config, bad argument, unusable interface) becomes one line on stderr and its exit code.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import sys
from collections.abc import Sequence

from trfcd.errors import TrfcdError

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("trfcd.daemon", "run the estimation daemon on a CAN bus (the default)"),
    "replay": ("trfcd.replay", "run the pipeline offline over a candump log"),
    "demo": ("trfcd.demo", "simulator + daemon on an in-process virtual bus, with a live table"),
    "evaluate": ("trfcd.evaluate", "score the estimator on simulated scenarios against truth"),
    "bench": ("trfcd.bench", "measure latency, throughput and load"),
    "train": ("trfcd.training.train", "generate data with the simulator and train the TDNN (needs .[train])"),
}

log = logging.getLogger("trfcd")


def _build_parser(command: str) -> argparse.ArgumentParser:
    module_name, help_text = COMMANDS[command]
    prog = "trfcd" if command == "run" else f"trfcd {command}"
    parser = argparse.ArgumentParser(prog=prog, description=help_text)
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="debug log output (-vv: the MQTT client's packets too)"
    )
    module = importlib.import_module(module_name)
    module.add_arguments(parser)
    return parser


def _print_usage() -> None:
    lines = [
        "usage: trfcd [options]            run the daemon (see trfcd --help)",
        "       trfcd COMMAND [options]",
        "",
    ]
    lines += [f"  {name:<9} {help_text}" for name, (_, help_text) in COMMANDS.items()]
    print("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help") and len(argv) == 1:
        _print_usage()
        print()
    command = "run"
    if argv and argv[0] in COMMANDS:
        command = argv.pop(0)
    elif argv and not argv[0].startswith("-"):
        print(f"trfcd: unknown command {argv[0]!r} (commands: {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    try:
        parser = _build_parser(command)
        args = parser.parse_args(argv)
        from trfcd.logsetup import setup_logging

        setup_logging(args.verbose)
        code = int(module_run(command, args) or 0)
        # Interpreter teardown collects every object scipy & co. created (0.3-0.9 s measured on a loaded 2-core
        # machine); frozen objects are skipped, so SIGTERM -> exit stays well within 1 s (issue 5).
        gc.freeze()
        return code
    except TrfcdError as exc:
        print(f"trfcd: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


def module_run(command: str, args: argparse.Namespace) -> int:
    module = importlib.import_module(COMMANDS[command][0])
    return module.run(args)


if __name__ == "__main__":
    sys.exit(main())
