"""``coff show``: draw one cooperative frame of any dataset coff reads as a BEV PNG."""
from __future__ import annotations

import argparse
from pathlib import Path

from coff.data.datasets import add_dataset_arguments, dataset_from_args
from coff.data.render import render_frame


def add_commands(subparsers) -> None:
    """Register ``coff show``."""
    show = subparsers.add_parser("show", help="draw one frame (points, GT, agents) as a BEV PNG",
                                 description="Draw one frame (OPV2V, V2XSet, V2V4Real or KITTI) in the receiver's frame.")
    show.add_argument("root", type=Path, help="dataset root (holds train/ validate/ test/, or KITTI's training/)")
    show.add_argument("--split", default="test", help="split folder (default: test)")
    show.add_argument("--scenario", default=None, help="scenario name (default: the first)")
    show.add_argument("--frame", default="0",
                      help="a timestamp (e.g. 000068) or an index into the scenario's timestamps (default: 0)")
    show.add_argument("--max-senders", type=int, default=None, help="keep at most this many nearest senders")
    show.add_argument("--range", dest="view_range", type=float, default=None,
                      help="half-width of the view in metres (default: fit objects and agents)")
    show.add_argument("--out", type=Path, default=Path("frame.png"), help="output PNG (default: frame.png)")
    add_dataset_arguments(show)
    show.set_defaults(func=run_show)


def resolve_timestamp(timestamps: list[str], frame: str) -> str:
    """An exact timestamp wins; otherwise ``frame`` is an index (negative counts from the end)."""
    if frame in timestamps:
        return frame
    try:
        index = int(frame)
    except ValueError:
        raise ValueError(f"--frame {frame!r} is neither a timestamp nor an index; "
                         f"timestamps run {timestamps[0]}..{timestamps[-1]}") from None
    if not -len(timestamps) <= index < len(timestamps):
        raise ValueError(f"--frame {index} out of range: the scenario has {len(timestamps)} frames")
    return timestamps[index]


def run_show(args: argparse.Namespace) -> int:
    """Read the frame named by the arguments and write its PNG."""
    if args.view_range is not None and not args.view_range > 0:
        raise ValueError(f"--range must be a half-width > 0 metres, got {args.view_range:g}")
    if args.max_senders is not None and args.max_senders < 0:
        raise ValueError(f"--max-senders must be >= 0, got {args.max_senders}")
    dataset = dataset_from_args(args, args.root, args.split, max_senders=args.max_senders)
    scenarios = dataset.scenarios()
    if not scenarios:
        raise ValueError(f"no scenarios under {args.root / args.split}")
    scenario = args.scenario or scenarios[0]
    if scenario not in scenarios:
        raise ValueError(f"unknown scenario {scenario!r}; have {', '.join(scenarios)}")
    timestamps = dataset.timestamps(scenario)
    if not timestamps:
        raise ValueError(f"scenario {scenario!r} has no complete frames")
    frame = dataset.frame(scenario, resolve_timestamp(timestamps, args.frame))
    out = render_frame(frame, args.out, view_range_m=args.view_range)
    print(f"wrote {out} ({scenario}/{frame.timestamp}, {len(frame.agents)} agents, {len(frame.gt.ids)} objects)")
    return 0
