"""``dtd-infer --bag``: the ROS bag options of dtd-infer and their run (:func:`dtd_runtime.ros.process_bag`).

    dtd-infer --bag IN --left-topic T --right-topic T [--left-info-topic T --right-info-topic T |
              --calib FILE] --out-bag OUT [--output-ns /dtd] [--sync-tolerance-ms 5] [--copy-input]

Every engine option of dtd-infer (``--model``, ``--backend``, ``--precision``,
``--num-disparities``, ``--crop-bottom``, ``--threads``, ...) applies as for image files.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import DTDError, UsageError
from dtd_runtime.stereo import StereoDepth

#: options that only make sense with --bag (dest names)
BAG_ONLY = ("left_topic", "right_topic", "left_info_topic", "right_info_topic", "out_bag", "copy_input")


def add_bag_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--bag`` option group of dtd-infer."""
    g = parser.add_argument_group("ROS bags (extra [ros])")
    g.add_argument("--bag", metavar="IN", help="ROS 2 bag folder (mcap or sqlite3) or ROS 1 .bag to run over")
    g.add_argument("--left-topic", metavar="T", help="left image topic (sensor_msgs Image or CompressedImage)")
    g.add_argument("--right-topic", metavar="T", help="right image topic")
    g.add_argument("--left-info-topic", metavar="T",
                   help="left CameraInfo topic (default: camera_info next to the image topic)")
    g.add_argument("--right-info-topic", metavar="T", help="right CameraInfo topic")
    g.add_argument("--out-bag", metavar="OUT", help="output bag (same kind and storage as IN), must not exist")
    g.add_argument("--output-ns", default="/dtd", metavar="NS", help="namespace of the output topics (default /dtd)")
    g.add_argument("--sync-tolerance-ms", type=float, default=5.0, metavar="MS",
                   help="largest left/right header stamp difference of a pair, ms (default 5)")
    g.add_argument("--copy-input", action="store_true", help="also copy the image topics and their camera_info")


def check_bag_arguments(args: argparse.Namespace) -> None:
    """:class:`UsageError` for bag options without ``--bag`` (or file options with it)."""
    if args.bag is None:
        given = [d for d in BAG_ONLY if getattr(args, d)]
        if given:
            raise UsageError(f"--{given[0].replace('_', '-')} needs --bag")
        return
    clash = [n for n, v in (("LEFT RIGHT", args.left or args.right), ("--pairs", args.pairs), ("--demo", args.demo),
                            ("--out-dir", args.out_dir), ("--save", args.save)) if v]
    if clash:
        raise UsageError(f"--bag writes a bag (--out-bag); drop {clash[0]}")
    missing = [o for o, v in (("--left-topic", args.left_topic), ("--right-topic", args.right_topic),
                              ("--out-bag", args.out_bag)) if not v]
    if missing:
        raise UsageError(f"--bag needs {', '.join(missing)}")
    if (args.left_info_topic or args.right_info_topic) and (args.calib or args.focal is not None):
        raise UsageError("give the camera_info topics or --calib FILE / --focal/--baseline, not both")


def run_bag(args: argparse.Namespace, calibration: StereoCalibration | None,
            make_engine: Callable[[], StereoDepth]) -> int:
    """Run one bag; summary on stdout; exit 0, or the code of the skipped pairs' errors."""
    from dtd_runtime.ros import process_bag, require_rosbags

    require_rosbags()  # before loading a model
    engine = make_engine()
    summary = process_bag(args.bag, args.out_bag, engine, args.left_topic, args.right_topic,
                          left_info_topic=args.left_info_topic, right_info_topic=args.right_info_topic,
                          calibration=calibration, output_ns=args.output_ns,
                          sync_tolerance_ms=args.sync_tolerance_ms, copy_input=args.copy_input,
                          progress=False if args.no_progress else None)
    head, *skipped = summary.lines()
    print(f"dtd-infer: {head}")
    for line in skipped:
        print(f"dtd-infer: {line}", file=sys.stderr)
    codes = {s.exit_code for s in summary.skipped}
    if not codes:
        return 0
    return codes.pop() if len(codes) == 1 else DTDError.exit_code
