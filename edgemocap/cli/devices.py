"""`edgemocap devices`: list attached depth cameras and the source that opens each."""

from __future__ import annotations

import argparse
import sys

from edgemocap import devices as dev
from edgemocap.errors import SourceError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-depthai", action="store_true",
                        help="skip DepthAI's own discovery (it takes about a second)")


def run(args: argparse.Namespace) -> int:
    found = []
    usb_error = None
    try:
        found += dev.list_usb_devices()
    except SourceError as exc:
        usb_error = exc
    if not args.no_depthai:
        usb_ids = {d.usb_id for d in found if d.via == "usb" and d.source == "depthai"}
        oaks = dev.list_depthai()
        # An OAK on USB shows up twice (USB id and DepthAI); keep DepthAI's row, it has the id.
        if oaks and usb_ids:
            found = [d for d in found if not (d.via == "usb" and d.source == "depthai")]
        found += oaks
    if found:
        print(dev.format_table(found))
    else:
        print("no depth camera found")
    if usb_error is not None:
        if found:
            print(f"warning: {usb_error}", file=sys.stderr)
            return 0
        raise usb_error
    return 0
