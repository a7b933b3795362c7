"""`edgemocap daemon --config FILE`: the headless service (see `edgemocap.daemon`)."""

from __future__ import annotations

import argparse

from edgemocap.config import load_daemon_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE",
                        help="daemon TOML config (see firmware_cfg/daemon-*.toml)")
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="overrides [daemon] log_level")


def run(args: argparse.Namespace) -> int:
    from edgemocap.daemon import run_in_foreground

    config = load_daemon_config(args.config)
    stats = run_in_foreground(config, args.log_level or config.daemon.log_level)
    print(f"processed {stats.frames_processed} frames ({stats.frames_ok} ok), "
          f"dropped {stats.frames_dropped}, bad {stats.bad_frames}")
    return 0
