"""`edgemocap track --source SRC [--actor FILE] [--jsonl F] [--bvh F] [--vmc H:P] [--bvh-stream P]`.

The same engine as the daemon (source -> tracker -> sinks, faults counted, files finalised on
Ctrl-C), configured from the command line instead of a TOML file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from edgemocap.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", required=True,
                        help="replay:DIR, depthai[:DEVICE_ID] or openni[:URI or FILE.oni]")
    parser.add_argument("--profile", default=None, help="device profile (firmware_cfg/*.toml)")
    parser.add_argument("--actor", default=None, help="actor.json from `edgemocap calibrate`")
    parser.add_argument("--jsonl", default=None, help="write the pose stream (JSON Lines) here")
    parser.add_argument("--bvh", default=None, help="write a BVH file here")
    parser.add_argument("--bvh-units", choices=("m", "cm"), default="cm")
    parser.add_argument("--vmc", default=None, metavar="HOST:PORT",
                        help="send VMC (OSC/UDP) to this address, e.g. 127.0.0.1:39539")
    parser.add_argument("--bvh-stream", type=int, default=None, metavar="PORT",
                        help="serve an Axis-Neuron-style BVH stream on 127.0.0.1:PORT (7001)")
    parser.add_argument("--bvh-stream-host", default="127.0.0.1",
                        help="address the BVH stream binds to (default localhost only)")
    parser.add_argument("--realtime", action="store_true",
                        help="replay at the recording's pace (default: as fast as possible)")
    parser.add_argument("--loop", action="store_true", help="replay: start again at the end")
    parser.add_argument("--lookahead", type=int, choices=(0, 1), default=1, metavar="FRAMES",
                        help="1 (default): write each pose a frame late, averaged with its "
                             "neighbours; 0: as soon as it is tracked (a frame less latency)")
    parser.add_argument("--forest", default=None, help="forest .npz (default: bundled)")
    parser.add_argument("--database", default=None, help="pose database .npz (default: bundled)")
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        default="INFO")


def parse_host_port(text: str, option: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    try:
        number = int(port)
    except ValueError:
        raise ConfigError(f"{option}: expected HOST:PORT, got {text!r}") from None
    if not 0 < number < 65536:
        raise ConfigError(f"{option}: port {number} out of range 1..65535")
    return host or "127.0.0.1", number


def run(args: argparse.Namespace) -> int:
    from edgemocap.config import (
        BvhSinkConfig,
        BvhStreamSinkConfig,
        DaemonConfig,
        DaemonSettings,
        JsonlSinkConfig,
        SinksConfig,
        SourceConfig,
        TrackerConfig,
        VmcSinkConfig,
    )
    from edgemocap.daemon import run_in_foreground
    from edgemocap.sources.base import open_source, parse_source_spec

    sinks = SinksConfig(
        jsonl=JsonlSinkConfig(Path(args.jsonl)) if args.jsonl else None,
        bvh=BvhSinkConfig(Path(args.bvh), args.bvh_units) if args.bvh else None,
        vmc=VmcSinkConfig(*parse_host_port(args.vmc, "--vmc")) if args.vmc else None,
        bvh_stream=(BvhStreamSinkConfig(args.bvh_stream_host, args.bvh_stream, args.bvh_units)
                    if args.bvh_stream is not None else None),
    )
    if not any((sinks.jsonl, sinks.bvh, sinks.vmc, sinks.bvh_stream)):
        print("note: no output chosen (--jsonl, --bvh, --vmc, --bvh-stream); tracking only")
    for path in (args.jsonl, args.bvh):
        if path and not Path(path).resolve().parent.is_dir():
            raise ConfigError(f"{path}: its folder does not exist")
    if parse_source_spec(args.source)[0] == "replay":
        # a recording is there or it is not: say so now, not after loading the models and
        # the retries a camera gets
        with open_source(args.source, profile=args.profile):
            pass
    config = DaemonConfig(
        source=SourceConfig(args.source, args.profile, realtime=args.realtime, loop=args.loop),
        tracker=TrackerConfig(Path(args.actor) if args.actor else None,
                              Path(args.forest) if args.forest else None,
                              Path(args.database) if args.database else None,
                              lookahead_frames=args.lookahead),
        sinks=sinks,
        daemon=DaemonSettings(status_interval_s=5.0, max_reconnects=3, log_level=args.log_level),
    )
    stats = run_in_foreground(config, args.log_level)
    print(f"tracked {stats.frames_ok} of {stats.frames_processed} frames "
          f"(dropped {stats.frames_dropped}, bad {stats.bad_frames})")
    for path in (args.jsonl, args.bvh):
        if path:
            print(f"wrote {path}")
    return 0
