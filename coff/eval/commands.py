"""``coff eval``, ``coff calibrate`` and ``coff demo``: parse arguments, call coff.eval."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from coff.data.datasets import add_dataset_arguments, resolve_split
from coff.eval.records import GT_RULES, PROTOCOLS
from coff.geometry.grid import EVAL_REGIONS
from coff.model.runtime import add_backend_argument


def add_commands(subparsers) -> None:
    """Register eval, calibrate, reproduce, robustness and demo."""
    for add in (_add_eval, _add_calibrate, _add_reproduce, _add_robustness, _add_demo):
        add(subparsers)


def _add_eval(subparsers) -> None:
    p = subparsers.add_parser("eval", help="run every fusion method on a split; write metrics.json and report.md")
    p.add_argument("--data", required=True, type=Path, help="dataset root (OPV2V layout, V2V4Real, V2XSet or KITTI)")
    p.add_argument("--split", help="split folder (default: test; KITTI: taken from the layout, training if present)")
    p.add_argument("--out", default=Path("report"), type=Path)
    p.add_argument("--predictions", type=Path,
                   help="score a folder of `coff detect` output (<scenario>/<timestamp>.json) instead of "
                        "running the detectors; writes OUT/predictions_metrics.json")
    add_dataset_arguments(p)
    add_channel_arguments(p)
    _common(p)
    _add_workers(p)
    p.set_defaults(func=cmd_eval)


def _add_calibrate(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="search CoFF's constants on the validation split")
    p.add_argument("--data", required=True, type=Path)
    p.add_argument("--weights", default="coff", help="the detector to calibrate on (default: the CoFF-trained one)")
    p.add_argument("--align", choices=("features", "points"),
                   help="sender alignment (default: the one the weights were trained with)")
    p.add_argument("--out", default=Path("calib.yaml"), type=Path, help="FusionConfig YAML to write")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--val-split", default="validate")
    p.add_argument("--test-split", default="test", help="split on which paper and calibrated constants are compared "
                                                         "('none' to skip)")
    p.add_argument("--fusion-config", type=Path, help="start from this FusionConfig (s_mode etc.)")
    p.add_argument("--rounds", type=int, default=2, help="coordinate-search passes")
    p.add_argument("--max-branch-share", type=float, default=0.8,
                   help="X must decide: no branch of X may hold more than this share of the validation senders "
                        "(1: no limit)")
    p.add_argument("--min-x-spread", type=float, default=0.2,
                   help="X must decide: its p90 - p10 over the validation senders must be at least this (0: no limit)")
    p.add_argument("--max-frames", type=int, help="use at most this many frames per split")
    p.add_argument("--min-points", type=int, default=1)
    p.add_argument("--device", default="auto")
    add_backend_argument(p)
    add_dataset_arguments(p)
    p.set_defaults(func=cmd_calibrate)


def _add_reproduce(subparsers) -> None:
    p = subparsers.add_parser("reproduce", help="simulate the >= 300-frame test set, evaluate every protocol, "
                                                 "write the report with 95%% intervals")
    p.add_argument("--out", default=Path("report/reproduce"), type=Path)
    p.add_argument("--data", type=Path, help="where the test set is simulated (default OUT/data)")
    p.add_argument("--seed", type=int, default=7000, help="test-set seed (never used in training)")
    p.add_argument("--scenarios-per-row", type=int, default=36, help="scenes per scenario kind (1-3 senders in turn)")
    p.add_argument("--frames", type=int, default=3, help="frames per scene")
    p.add_argument("--protocols", nargs="+", default=["broadcast", "per-method", "paper"], choices=PROTOCOLS)
    p.add_argument("--studies", action="store_true",
                   help="also run the Y / X sensitivity and 1-3 sender studies (3x slower; the demo has them)")
    _common(p)
    _add_workers(p)
    p.set_defaults(func=cmd_reproduce)


# coff.eval.robustness.SWEEPS' names, here so that the parser imports no torch (a test keeps them equal)
ROBUSTNESS_SWEEPS = ("pose_noise", "pose_bias", "delay", "loss", "attack")


def _add_robustness(subparsers) -> None:
    p = subparsers.add_parser("robustness", help="AP against pose error, delay, loss, mixed sensors and attacks, "
                                                  "with and without the defence -> OUT/robustness.md")
    p.add_argument("--out", default=Path("report/robustness"), type=Path)
    p.add_argument("--data", type=Path, help="an OPV2V-layout set with >= 4 frames per scene (default: simulate "
                                             "OUT/data, the demo's three rows)")
    p.add_argument("--split", default="test")
    p.add_argument("--sim-seed", type=int, default=2021, help="seed of the simulated set")
    p.add_argument("--scenarios-per-row", type=int, default=2, help="simulated scenes per scenario kind")
    p.add_argument("--frames", type=int, default=5, help="frames per simulated scene (the first 3 are history)")
    p.add_argument("--no-mixed-sensors", action="store_true", help="skip the VLP-16 / HDL-64 mixes (4 more sets)")
    p.add_argument("--sweeps", nargs="+", choices=ROBUSTNESS_SWEEPS, default=list(ROBUSTNESS_SWEEPS),
                   help="which sweeps to run (default: all; the attack sweep's white-box PGD is the slow one)")
    p.add_argument("--seed", type=int, default=0, help="seed of every perturbation")
    _add_pose_correction(p)
    add_dataset_arguments(p)
    _common(p)
    p.set_defaults(func=cmd_robustness)


def _add_demo(subparsers) -> None:
    p = subparsers.add_parser("demo", help="simulate a small test set, run every method, write the report")
    p.add_argument("--out", default=Path("report"), type=Path)
    p.add_argument("--data", type=Path, help="where the demo set is simulated (default OUT/data)")
    p.add_argument("--seed", type=int, default=2021)
    p.add_argument("--scenarios-per-row", type=int, default=3)
    p.add_argument("--frames", type=int, default=3, help="frames per scenario")
    _common(p)
    _add_workers(p)
    p.set_defaults(func=cmd_demo)


def _workers(text: str) -> str | int:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or auto, got {text!r}")
    return value


def _add_workers(p) -> None:
    p.add_argument("--workers", type=_workers, default=1,
                   help="processes that share the frames, each with OMP_NUM_THREADS / N threads (default 1; auto: "
                        "one per CPU with >= 8 frames each, one on CUDA; docs/usage.md)")


def _pair(text: str) -> tuple[float, float]:
    try:
        xy, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected XY_M,YAW_DEG (two numbers), got {text!r}") from None
    return xy, yaw


def _add_pose_correction(p) -> None:
    p.add_argument("--pose-correction", choices=("on", "off"), default="on",
                   help="with the defence on: the agreement gate refits the pose of a sender it would drop on the "
                        "cars both see, and keeps it if they then agree (default on; docs/robustness.md)")


def add_channel_arguments(p: argparse.ArgumentParser) -> None:
    """What happens between the senders and the receiver (coff.channel.perturb) and the receiver's defence."""
    g = p.add_argument_group("channel", "perturbations of what the receiver gets (never the ground truth), seeded")
    g.add_argument("--pose-noise", type=_pair, default=(0.0, 0.0), metavar="XY_M,YAW_DEG",
                   help="Gaussian error on each sender's pose: sigma of x and y (m) and of yaw (deg)")
    g.add_argument("--pose-bias", type=_pair, default=(0.0, 0.0), metavar="XY_M,YAW_DEG",
                   help="constant error on each sender's pose: along world x (m) and yaw (deg)")
    g.add_argument("--delay-ms", type=float, default=0.0, help="senders' observations this much older (100 ms steps)")
    g.add_argument("--drop", type=float, default=0.0, help="probability that a sender's message is lost")
    g.add_argument("--attack", choices=("pgd", "spoof", "erase", "replay"),
                   help="the nearest sender is malicious (docs/robustness.md)")
    g.add_argument("--pgd-eps", type=float, default=0.5, help="PGD bound, in the feature map's units")
    g.add_argument("--defence", choices=("on", "off"), default="on",
                   help="the receiver refutes boxes its own LiDAR sees through (default on)")
    _add_pose_correction(g)
    g.add_argument("--seed", type=int, default=0, help="seed of every perturbation")


def channel_from_args(args):
    """(Perturbation, DefenceConfig) of the parsed flags."""
    from coff.channel.perturb import Perturbation
    from coff.fusion.defence import DefenceConfig

    perturbation = Perturbation(pose_noise=args.pose_noise, pose_bias=args.pose_bias, delay_ms=args.delay_ms,
                                drop=args.drop, attack=args.attack, pgd_eps=args.pgd_eps, seed=args.seed)
    return perturbation, DefenceConfig(enabled=args.defence == "on", correct_pose=args.pose_correction == "on")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--protocol", choices=PROTOCOLS, default="per-method",
                   help="per-method: each method on weights trained with its own fusion (coff/weights/<method>), "
                        "fed the senders' whole maps; paper: one extractor (--weights) for every method, scored in "
                        "the paper's front region; broadcast: the per-method weights fed the V2V nodes' message "
                        "unless --message says otherwise")
    p.add_argument("--weights-dir", type=Path,
                   help="per-method / broadcast: folder holding <name>/ run folders or <name>.safetensors, named as "
                        "the protocol's weights (default: shipped)")
    p.add_argument("--weights", default="fcooper", help="paper protocol: the one extractor (shipped name or checkpoint)")
    p.add_argument("--trained-weights", default="coff",
                   help="paper protocol: CoFF-trained weights for the coff_trained column ('none' to skip)")
    p.add_argument("--align", choices=("features", "points"),
                   help="force the sender alignment (default: what each detector was trained with)")
    p.add_argument("--fusion-config", type=Path, help="FusionConfig YAML (e.g. from coff calibrate)")
    p.add_argument("--min-points", type=int, default=1, help="GT needs >= this many points in any agent (0: all cars)")
    p.add_argument("--gt-rule", choices=GT_RULES, default="coff",
                   help="which GT boxes count: coff (BEV centre in range, >= --min-points points) or opencood "
                        "(all 8 corners inside the x, y, z range, no visibility test; docs/data-format.md)")
    p.add_argument("--iou", choices=("bev", "3d"), default="bev")
    p.add_argument("--region", choices=tuple(EVAL_REGIONS),
                   help="where GT and detections are scored: grid (the receiver's whole 360-degree grid) or paper "
                        "(the CoFF paper's front crop, x in [0, 70.4] m, y in [-40, 40] m); default: paper under "
                        "--protocol paper, grid otherwise")
    p.add_argument("--message", default="", metavar="SPEC",
                   help="fuse what the receiver decodes from real V2V messages of this setting, e.g. full, "
                        "sparse8, sparse16,select=0.3:2 (docs/wire-format.md); bytes and AP in one report")
    p.add_argument("--link-mbps", type=float, help="link model: the senders' messages share one channel of this "
                   "rate; late (after --link-budget-ms) or lost ones are not fused (default: no link model)")
    p.add_argument("--link-delay-ms", type=float, default=0.0, help="link model: delay after serialisation")
    p.add_argument("--link-loss", type=float, default=0.0, help="link model: probability a message is lost")
    p.add_argument("--link-budget-ms", type=float, default=60.0,
                   help="link model: a message must arrive this long after capture to be fused")
    p.add_argument("--no-studies", action="store_true", help="skip the Y / X sensitivity and 1-3 sender studies")
    p.add_argument("--max-frames", type=int)
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the 95%% intervals (0: none)")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto")
    add_backend_argument(p)


def _configs(args):
    from coff.eval.records import EvalConfig
    from coff.fusion.config import FusionConfig

    if getattr(args, "max_frames", None) is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
    if getattr(args, "bootstrap", 0) < 0:
        raise ValueError(f"--bootstrap must be >= 0 (0: no intervals), got {args.bootstrap}")
    if args.min_points < 0:
        raise ValueError(f"--min-points must be >= 0, got {args.min_points}")
    fusion_cfg = FusionConfig.from_yaml(args.fusion_config) if getattr(args, "fusion_config", None) else FusionConfig()
    cfg = EvalConfig(min_points=args.min_points, iou=getattr(args, "iou", "bev"), gt_rule=getattr(args, "gt_rule", "coff"),
                     region=eval_region(args),
                     bootstrap=getattr(args, "bootstrap", 1000), message=_message(_message_spec(args)),
                     **_link(args),
                     sensitivity=not getattr(args, "no_studies", False),
                     senders_study=not getattr(args, "no_studies", False))
    return fusion_cfg, cfg


def eval_region(args) -> str:
    """``--region``, or the protocol's own: the paper's front crop under ``--protocol paper``, the grid otherwise."""
    region = getattr(args, "region", None)
    return region or ("paper" if getattr(args, "protocol", None) == "paper" else "grid")


def _message_spec(args) -> str:
    """``--message``, or under ``--protocol broadcast`` the V2V nodes' message when none is given."""
    from coff.v2v.share import BROADCAST_MESSAGE

    spec = getattr(args, "message", "")
    return spec or (BROADCAST_MESSAGE if getattr(args, "protocol", None) == "broadcast" else "")


def _message(spec: str) -> str:
    """``--message``: the canonical spec ("" for none); a bad one is a ValueError naming the flag."""
    if not spec:
        return ""
    from coff.v2v.share import MessageConfig

    try:
        return MessageConfig.parse(spec).name
    except ValueError as err:
        raise ValueError(f"--message: {err}") from None


def _link(args) -> dict:
    """The EvalConfig link fields of the --link-* flags ({} without --link-mbps); bad values name their flag."""
    if getattr(args, "link_mbps", None) is None:
        return {}
    from coff.v2v.link import LinkModel

    LinkModel(args.link_mbps, args.link_delay_ms, args.link_loss)  # ValueError naming the flag
    if not args.link_budget_ms > 0:
        raise ValueError(f"--link-budget-ms {args.link_budget_ms}: expected a deadline > 0 ms")
    return {"link_mbps": args.link_mbps, "link_delay_ms": args.link_delay_ms, "link_loss": args.link_loss,
            "link_budget_ms": args.link_budget_ms}


def _evaluate(args, data: Path, split: str, out: Path | None = None) -> dict:
    from coff.eval.experiments import evaluate_split
    from coff.eval.report import main_table

    fusion_cfg, cfg = _configs(args)
    perturbation, defence = channel_from_args(args) if hasattr(args, "pose_noise") else (None, None)
    summary, paths = evaluate_split(data, split, args.weights, out or args.out, args.trained_weights, fusion_cfg, cfg,
                                    args.device, args.max_frames, protocol=args.protocol,
                                    weights_dir=args.weights_dir, align=args.align,
                                    format=getattr(args, "format", "auto"), ego=getattr(args, "ego", None),
                                    perturbation=perturbation, defence=defence,
                                    skip_first=perturbation.history_frames if perturbation else 0,
                                    workers=getattr(args, "workers", 1))
    print(main_table(summary))
    print(f"wrote {paths['metrics']} and {paths['report']} ({len(paths) - 2} figures)")
    return summary


def cmd_eval(args) -> int:
    args.data, args.split = resolve_split(args.data, args.split, args.format)
    if args.predictions is not None:
        from coff.eval.predictions import evaluate_predictions, predictions_table

        _, cfg = _configs(args)
        summary, path = evaluate_predictions(args.data, args.split, args.predictions, args.out, cfg,
                                             format=args.format, ego=args.ego, max_frames=args.max_frames)
        print(predictions_table(summary))
        print(f"wrote {path}")
        return 0
    _evaluate(args, args.data, args.split)
    return 0


def cmd_calibrate(args) -> int:
    import dataclasses

    from coff.eval.calibrate import Decision, run_calibration
    from coff.fusion.pipeline import trained_alignment

    if args.out.exists() and not args.overwrite:
        raise ValueError(f"--out {args.out} exists; pass --overwrite to replace it, or choose another --out")
    if not (0 < args.max_branch_share <= 1 and args.min_x_spread >= 0):
        raise ValueError(f"--max-branch-share must be in (0, 1] and --min-x-spread >= 0, got "
                         f"{args.max_branch_share} and {args.min_x_spread}")
    fusion_cfg, cfg = _configs(args)
    fusion_cfg = dataclasses.replace(fusion_cfg, align=args.align or trained_alignment(args.weights))
    test_split = None if args.test_split == "none" else args.test_split
    result, path = run_calibration(args.data, args.weights, args.out, args.val_split, test_split, fusion_cfg, cfg,
                                   args.rounds, args.max_frames, args.device, format=args.format, ego=args.ego,
                                   decision=Decision(args.max_branch_share, args.min_x_spread))
    d = result.to_dict()
    print(f"validation AP: paper constants {d['validate_ap']['paper']:.4f} -> calibrated {d['validate_ap']['calibrated']:.4f}")
    print("calibrated: " + ", ".join(f"{k}={v:g}" for k, v in d["calibrated"].items()))
    for name in ("paper", "calibrated"):
        block = d["decision"][name]
        print(f"X on the validation senders, {name}: branches " + " / ".join(f"{100 * b:.0f}" for b in block["branches"])
              + f" %, spread {block['x_spread']:.2f}" + ("" if block["holds"] else " (X does not decide)"))
    for name, block in d["test"].items():
        print(f"test {name:>10}: AP {_fmt(block['all']['ap'])}  recall near {_fmt(block['near']['recall'])}"
              f"  far {_fmt(block['far']['recall'])}")
    print(f"wrote {path}")
    return 0


def _fmt(value) -> str:
    return "–" if value is None else f"{100 * value:.1f}%"


def cmd_demo(args) -> int:
    from coff.eval.demo_data import make_demo_data

    start = time.perf_counter()
    data = args.data or args.out / "data"
    make_demo_data(data, "test", args.seed, args.scenarios_per_row, args.frames)
    _evaluate(args, data, "test")
    print(f"demo finished in {time.perf_counter() - start:.0f} s. Its {args.scenarios_per_row * 3 * args.frames} frames "
          "are too few to rank close methods: `make reproduce` (coff reproduce) runs the 324-frame comparison.")
    return 0


def cmd_reproduce(args) -> int:
    from coff.eval.demo_data import make_demo_data
    from coff.eval.reproduce import write_reproduce_report

    start = time.perf_counter()
    data = args.data or args.out / "data"
    make_demo_data(data, "test", args.seed, args.scenarios_per_row, args.frames)
    args.no_studies = args.no_studies or not args.studies
    summaries = {}
    for protocol in args.protocols:
        args.protocol = protocol
        summaries[protocol] = _evaluate(args, data, "test", args.out / protocol)
    path = write_reproduce_report(summaries, args.out)
    print(f"wrote {path}; reproduce finished in {time.perf_counter() - start:.0f} s")
    return 0


def cmd_robustness(args) -> int:
    from coff.data.datasets import open_dataset
    from coff.eval.demo_data import make_demo_data
    from coff.eval.protocols import load_weight_set
    from coff.model.device import resolve_device
    from coff.eval.robustness import SWEEPS, mixed_sensor_rows, run_sweeps, write_robustness_report
    from coff.fusion.defence import DefenceConfig

    start = time.perf_counter()
    if args.frames < 4:
        raise ValueError(f"--frames must be >= 4 (3 frames of history for the 300 ms delay), got {args.frames}")
    data = args.data or args.out / "data"
    if args.data is None:
        make_demo_data(data, args.split, args.sim_seed, args.scenarios_per_row, args.frames)
    args.no_studies = True
    fusion_cfg, cfg = _configs(args)
    device = resolve_device(args.device)
    weight_set, context = load_weight_set(args.protocol, args.weights, args.trained_weights, args.weights_dir, device,
                                          args.align)
    context = {"data": str(data), "split": args.split, **context, "device": device,
               "command": "coff robustness " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in
                                                        (("out", args.out), ("seed", args.seed)))}
    dataset = open_dataset(data, args.split, format=args.format, ego=args.ego)
    results = run_sweeps(dataset, weight_set, args.out, cfg, fusion_cfg, context, seed=args.seed,
                         sweeps={name: SWEEPS[name] for name in args.sweeps},
                         defence=DefenceConfig(correct_pose=args.pose_correction == "on"), max_frames=args.max_frames)
    if args.data is None and not args.no_mixed_sensors:
        results["sweeps"]["mixed_sensors"] = mixed_sensor_rows(args.out / "mixed", args.sim_seed, args.scenarios_per_row,
                                                               args.frames, weight_set, cfg, fusion_cfg, context)
    path = write_robustness_report(results, args.out, context)
    print(f"wrote {path}; robustness finished in {time.perf_counter() - start:.0f} s")
    return 0
