"""The `edgemocap` command line. One module per subcommand in this package.

Each subcommand module defines `add_arguments(parser)` and `run(args) -> int`. Modules are
imported only when their subcommand runs, so `edgemocap --help` stays fast and a missing
optional extra breaks only the subcommand that needs it.
Exit codes: 0 success, 1 a failure the message explains, 2 bad usage.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from edgemocap.errors import EdgemocapError

SUBCOMMANDS = {
    "demo": "render a bundled motion, track it, print accuracy and fps, write a BVH",
    "track": "track a depth source, write JSONL/BVH, stream VMC or BVH",
    "calibrate": "T-pose calibration of a performer, writes actor.json",
    "record": "save a depth source to a recording folder",
    "render": "synthetic depth recording with ground truth from a CMU motion",
    "convert": "convert a CMU ASF/AMC motion to BVH",
    "devices": "list attached depth cameras and the source that opens each",
    "daemon": "headless service: source -> tracker -> sinks from a TOML config",
    "validate-config": "check a daemon TOML config and exit",
    "bench": "per-stage timings and fps, side by side with a stock-library reference",
    "build-db": "rebuild the bundled pose database from CMU ASF/AMC files",
    "train-forest": "retrain the bundled body-part forest from CMU motions",
    "eval": "the paper's experiments: cross-validation and ablation",
}


def _module_name(command: str) -> str:
    return "edgemocap.cli." + command.replace("-", "_")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edgemocap", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for name, help_text in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _version() -> str:
    from edgemocap import __version__

    return f"edgemocap {__version__}"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in SUBCOMMANDS:
        parser = build_parser()
        parser.parse_args(argv)  # prints help / version, or exits 2 on an unknown command
        parser.print_help()
        return 2
    command, rest = argv[0], argv[1:]
    module = importlib.import_module(_module_name(command))
    parser = argparse.ArgumentParser(
        prog=f"edgemocap {command}", description=SUBCOMMANDS[command]
    )
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except EdgemocapError as exc:
        print(f"edgemocap {command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"edgemocap {command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
