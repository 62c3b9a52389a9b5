"""`rover-jax convert`: a ROS bag written as a log table (docs/interfaces.md, ROS bags)."""

from __future__ import annotations

import argparse
import sys

from .. import rovers
from ..bags import read_bag
from ..errors import UsageError
from ..logs import LOG_FORMATS, write_log


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "convert", help="write a ROS bag as a log table",
        description="Read a ROS 2 bag (a folder with metadata.yaml, or an .mcap file) or a "
                    "ROS 1 .bag through a topic map and write the log a fit would read from it "
                    "(CSV, Parquet or NPZ; measured channels empty where not sampled).")
    p.add_argument("bag", metavar="BAG")
    p.add_argument("--topics", metavar="MAP.json", default=None,
                   help="which topic and field gives each column (default: the common "
                        "case of rover_jax/bags.py DEFAULT_TOPICS)")
    p.add_argument("--rover", choices=rovers.names(), default="planar")
    p.add_argument("--out", metavar="FILE", required=True, help="log to write: "
                   + ", ".join(LOG_FORMATS))
    p.add_argument("--quiet", action="store_true", help="no summary line")
    return p


def run(args) -> int:
    if not args.out.lower().endswith(LOG_FORMATS):
        raise UsageError(f"--out {args.out}: use one of {', '.join(LOG_FORMATS)}")
    log = read_bag(args.bag, args.topics, rovers.get(args.rover).log_kind)
    write_log(args.out, log.columns, log.meta or None)
    if not args.quiet:
        print(f"convert: {len(log.t)} rows, {log.t[-1]:g} s, columns "
              f"{', '.join(c for c in log.columns if c != 't')} -> {args.out}", file=sys.stderr)
    return 0
