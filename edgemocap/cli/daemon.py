"""`edgemocap daemon --config FILE`: the headless service (see `edgemocap.daemon`)."""

from __future__ import annotations

import argparse
import logging

from edgemocap.config import load_daemon_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE",
                        help="daemon TOML config (see firmware_cfg/daemon-*.toml)")
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="overrides [daemon] log_level")


def run(args: argparse.Namespace) -> int:
    from edgemocap.daemon import Daemon

    config = load_daemon_config(args.config)
    logging.basicConfig(level=args.log_level or config.daemon.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    daemon = Daemon(config)
    daemon.install_signal_handlers()
    stats = daemon.run()
    print(f"processed {stats.frames_processed} frames ({stats.frames_ok} ok), "
          f"dropped {stats.frames_dropped}, bad {stats.bad_frames}")
    return 0
