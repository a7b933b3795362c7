"""`edgemocap bench [--frames N] [--json] [--threads 1|2] [--scaling] [--no-reference] [--turn D]`.

Tracks the bundled walk (rendered in memory with Kinect-like noise) after warm-up and prints
per-stage median / 95th-percentile milliseconds, fps, memory, threads and the machine; beside
it, the same work done by stock libraries (scikit-learn, SciPy, NumPy) on the same inputs, as
ratios measured in the same run, interleaved. `--scaling` adds KNN + prior + solve time against
database size (10k to 1M poses) and thread count. See `edgemocap.bench` for the method.
"""

from __future__ import annotations

import argparse
import sys


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(float(s)) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated pose counts, got {text!r}") from None
    if not sizes or min(sizes) < 100:
        raise argparse.ArgumentTypeError("database sizes must be >= 100")
    return sizes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=120, help="frames of the walk (30 fps)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    parser.add_argument("--threads", type=int, choices=(1, 2), default=None,
                        help="numba threads (default: numba's pool, NUMBA_NUM_THREADS)")
    parser.add_argument("--scaling", action="store_true",
                        help="also time KNN + prior + solve against database size and threads")
    parser.add_argument("--scaling-sizes", type=_sizes, default=None, metavar="N,N,...",
                        help="database sizes for --scaling (default 10000,50000,200000,1000000)")
    parser.add_argument("--scaling-frames", type=int, default=30,
                        help="frames replayed per database size and thread count (default 30)")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the stock-library reference pipeline")
    parser.add_argument("--reference-views", type=int, default=100,
                        help="synthetic views the reference scikit-learn forest is fitted on")
    parser.add_argument("--reference-frames", type=int, default=30,
                        help="frames the reference stages are timed on, evenly spaced (default 30)")
    parser.add_argument("--noise", choices=("kinect", "none"), default="kinect")
    parser.add_argument("--turn", type=float, default=0.0, metavar="DEG_PER_S",
                        help="the performer also turns in place at this rate (side-on and back "
                             "views cost more than the default facing walk); e.g. 90")


def run(args: argparse.Namespace) -> int:
    from edgemocap.bench import SCALING_SIZES, BenchOptions, format_report, run_bench, to_json

    options = BenchOptions(frames=args.frames, threads=args.threads,
                           reference=not args.no_reference,
                           reference_views=args.reference_views,
                           reference_frames=args.reference_frames, scaling=args.scaling,
                           scaling_sizes=args.scaling_sizes or SCALING_SIZES,
                           scaling_frames=args.scaling_frames, noise=args.noise,
                           turn_deg_per_s=args.turn)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr if args.json else sys.stdout, flush=True)

    result = run_bench(options, log=log)
    print(to_json(result) if args.json else "\n" + format_report(result))
    return 0
