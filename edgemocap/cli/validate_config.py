"""`edgemocap validate-config FILE`: check a daemon config or device profile and exit."""

from __future__ import annotations

import argparse
from pathlib import Path

from edgemocap.config import (
    DaemonConfig,
    DepthAIProfile,
    OpenNIProfile,
    load_config_file,
    resolve_profile,
)
from edgemocap.errors import EdgemocapError
from edgemocap.sources.base import open_source


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", metavar="FILE",
                        help="a daemon TOML config or a firmware_cfg/ device profile")


def run(args: argparse.Namespace) -> int:
    loaded = load_config_file(args.config)
    if isinstance(loaded, DaemonConfig):
        source = loaded.source
        scheme = source.spec.partition(":")[0]
        kind = {"depthai": DepthAIProfile, "openni": OpenNIProfile}.get(scheme)
        if source.profile is not None and kind is not None:
            resolve_profile(source.profile, kind, Path(args.config).resolve().parent)
        sinks = [name for name in ("jsonl", "bvh", "vmc", "bvh_stream")
                 if getattr(loaded.sinks, name) is not None]
        print(f"{args.config}: ok: daemon config, source {source.spec}"
              f"{' profile ' + source.profile if source.profile else ''}, "
              f"sinks: {', '.join(sinks) or 'none'}")
        if scheme == "replay":  # valid, but say now what the daemon would retry on
            try:
                with open_source(source.spec):
                    pass
            except EdgemocapError as exc:
                print(f"note: the recording cannot be opened yet ({exc}); the daemon will "
                      "keep retrying until it can")
    else:
        print(f"{args.config}: ok: {type(loaded).__name__} {loaded.name!r}")
    return 0
