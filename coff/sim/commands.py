"""``coff simulate``: write simulated cooperative scenarios in the OPV2V layout."""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
from pathlib import Path

from tqdm import tqdm

from coff.sim.lidar import BUILTIN_LIDARS
from coff.sim.scenes import SCENARIOS
from coff.sim.simulate import SPLITS, WORLDS, SimConfig, scenario_configs, simulate_scenario


def add_commands(subparsers) -> None:
    """Add the ``simulate`` sub-command."""
    # Flags default to None so that a --config file's values stand unless a flag is given.
    p = subparsers.add_parser("simulate", help="simulate cooperative LiDAR scenarios (OPV2V layout)")
    p.add_argument("--scenario", choices=(*SCENARIOS, "mix"),
                   help="layout; 'mix' rotates multilane, intersection, parking (default: the --config "
                        "file's scenario, else mix)")
    p.add_argument("--lidar", help=f"one of {BUILTIN_LIDARS} or a LiDAR YAML path (default: vlp16); the "
                                   "receiver's, and the senders' unless --sender-lidar is given")
    p.add_argument("--sender-lidar", dest="sender_lidar", metavar="NAME",
                   help=f"mixed sensors: every sender's LiDAR, one of {BUILTIN_LIDARS} or a YAML path; the "
                        "receiver (smallest cav id) keeps --lidar. Layout, traffic, GT and the receiver's "
                        "scans are those of the same run without this flag; only the senders' scans "
                        "differ, and folder names do not, so use another --out (default: --lidar)")
    p.add_argument("--world", choices=WORLDS,
                   help="realistic (default): terrain, clutter, people, sensor physics, randomised per scene; "
                        "clean: the first simulator's flat, empty world and plain sensor (for ablations)")
    p.add_argument("--senders", type=int, dest="n_senders", help="senders per scenario (default: 2)")
    p.add_argument("--scenarios", type=int, default=1, help="number of scenarios K (default: 1)")
    p.add_argument("--frames", type=int, dest="n_frames", help="frames per scenario at 10 Hz (default: 5)")
    p.add_argument("--split", choices=SPLITS, help="dataset split (default: train)")
    p.add_argument("--seed", type=int, help="random seed (default: 0)")
    p.add_argument("--min-distance", type=float, help="closest sender to the receiver, m (default: 10)")
    p.add_argument("--max-distance", type=float, help="farthest sender from the receiver, m (default: 60)")
    p.add_argument("--config", type=Path, help="SimConfig YAML; flags that are given override its fields")
    p.add_argument("--out", type=Path, required=True, help="dataset root (ROOT/<split>/<scenario>/...)")
    p.add_argument("--format", choices=("opv2v", "kitti"), default="opv2v",
                   help="opv2v (default): every agent, OPV2V layout; kitti: the receiver only, as KITTI object "
                        "samples (velodyne/calib/label_2 in OUT/<split>/, ids <scenario>_<timestamp>), labels "
                        "in the camera image, for single-vehicle detectors")
    p.add_argument("--overwrite", action="store_true",
                   help="replace scenario folders that already exist (default: refuse, nothing is written)")
    p.set_defaults(func=run_simulate)


def _kitti_ids(cfg: SimConfig) -> list[str]:
    return [f"{cfg.name}_{cfg.timestamp(f)}" for f in range(cfg.n_frames)]


def check_output(out: Path, configs: list[SimConfig], overwrite: bool, kitti: bool = False) -> None:
    """Refuse, before anything is written, an ``--out`` that is a file or holds these scenarios already."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, expected a dataset folder")
    if kitti:
        existing = [out / c.split / "velodyne" / f"{i}.bin" for c in configs for i in _kitti_ids(c)]
    else:
        existing = [out / c.split / c.name for c in configs]
    existing = [p for p in existing if p.exists()]
    if existing and not overwrite:
        names = ", ".join(p.name for p in existing[:3]) + (f" and {len(existing) - 3} more" if len(existing) > 3 else "")
        raise ValueError(f"{len(existing)} of these scenarios already exist in {existing[0].parent} ({names}); "
                         "pass --overwrite to replace them, or choose another --out or --seed")


def write_scenario(out: Path, cfg: SimConfig, bar) -> None:
    """Simulate one scenario into a hidden ``.<name>.partial`` folder, then move it into place.

    An interrupted run leaves no half-written scenario that a reader would take for a whole one, and
    with ``--overwrite`` the old folder is replaced only once the new one is complete (never mixed).
    """
    from coff.data.opv2v import write_frame, write_protocol  # lazily: the writer is another stage

    partial = f".{cfg.name}.partial"
    split_dir = out / cfg.split
    shutil.rmtree(split_dir / partial, ignore_errors=True)  # a previous interrupted run's leftovers
    write_protocol(out, cfg.split, partial, cfg.settings())
    for frame in simulate_scenario(cfg):
        write_frame(out, cfg.split, dataclasses.replace(frame, scenario=partial))
        bar.update(1)
    shutil.rmtree(split_dir / cfg.name, ignore_errors=True)
    os.replace(split_dir / partial, split_dir / cfg.name)


def write_kitti_scenario(out: Path, cfg: SimConfig, bar) -> None:
    """The receiver's frames of one scenario as KITTI samples in ``out/<split>/``."""
    from coff.data.kitti import write_kitti_sample

    for frame, frame_id in zip(simulate_scenario(cfg), _kitti_ids(cfg)):
        write_kitti_sample(out / cfg.split, frame, frame_id)
        bar.update(1)


def run_simulate(args: argparse.Namespace) -> int:
    """Simulate ``--scenarios`` scenarios and write them with the data package's OPV2V writer."""
    if args.scenarios < 1:
        raise ValueError("--scenarios must be at least 1")
    fields = {k: getattr(args, k) for k in ("lidar", "sender_lidar", "world", "n_senders", "n_frames", "split", "seed")
              if getattr(args, k) is not None}
    if args.scenario not in (None, "mix"):
        fields["scenario"] = args.scenario
    base = SimConfig.from_yaml(args.config, **fields) if args.config else SimConfig(**fields)
    lo, hi = base.sender_distance
    if args.min_distance is not None or args.max_distance is not None:
        base = dataclasses.replace(base, sender_distance=(args.min_distance if args.min_distance is not None else lo,
                                                          args.max_distance if args.max_distance is not None else hi))
    kind = args.scenario or (base.scenario if args.config else "mix")
    configs = scenario_configs(base, kind, args.scenarios)
    kitti = args.format == "kitti"
    check_output(args.out, configs, args.overwrite, kitti)
    with tqdm(total=sum(c.n_frames for c in configs), desc="simulate", unit="frame") as bar:
        for cfg in configs:
            (write_kitti_scenario if kitti else write_scenario)(args.out, cfg, bar)
    print(f"wrote {len(configs)} scenario(s), {bar.n} frames, to {args.out / base.split}")
    return 0
