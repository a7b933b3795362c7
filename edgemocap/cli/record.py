"""`edgemocap record --source SRC -o DIR [--frames N] [--seconds S]`: save a recording."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from edgemocap.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", required=True, metavar="SRC",
                        help="replay:DIR, depthai[:DEVICE_ID] or openni[:URI or FILE.oni]")
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="recording folder to create")
    parser.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    parser.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--profile", metavar="NAME_OR_FILE",
                        help="device profile (a firmware_cfg/ name or a TOML file)")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into an existing, non-empty folder")
    parser.add_argument("--fast", action="store_true",
                        help="replay sources: read as fast as possible instead of real time")


def run(args: argparse.Namespace) -> int:
    from edgemocap.recording import RecordingWriter, check_output_folder
    from edgemocap.sources import open_source

    if args.frames is not None and args.frames < 1:
        raise ConfigError("--frames must be at least 1")
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError("--seconds must be positive")
    out = check_output_folder(args.output, args.overwrite)
    options = {"realtime": not args.fast}
    if args.profile:
        options["profile"] = args.profile
    stop = threading.Event()

    def on_signal(_signum, _frame):
        stop.set()

    previous = signal.signal(signal.SIGTERM, on_signal)
    writer = None
    source = open_source(args.source, **options)
    started = time.monotonic()
    try:
        with source:
            for frame in source.frames():
                if writer is None:
                    writer = RecordingWriter(out, frame.intrinsics, fps=source.fps or 30.0,
                                             device=source.name)
                writer.write_frame(frame)
                if stop.is_set():
                    break
                if args.frames is not None and writer.count >= args.frames:
                    break
                if args.seconds is not None and time.monotonic() - started >= args.seconds:
                    break
    except KeyboardInterrupt:
        pass  # the frames written so far are a valid recording
    finally:
        signal.signal(signal.SIGTERM, previous)
        if writer is not None:
            writer.close()
    count = writer.count if writer is not None else 0
    print(f"recorded {count} frames to {out}", file=sys.stderr)
    return 0 if count else 1
