"""The paper's experiments, as the journey of a frame: every method over a split once, then every number.

One frame, in the order of :func:`process_frame`:

1. **which ground truth counts** (:mod:`coff.eval.ground_truth`);
2. **what the receiver gets**: the senders it uses and a sender's PGD attack
   (:mod:`coff.eval.received`; the channel's other effects already acted on the frame);
3. **the defence's agreement gate** on the senders' own boxes (:mod:`coff.eval.receiver_defence`);
4. **encode and fuse** every variant, each detector encoding the frame once (:mod:`coff.eval.encoding`);
5. **the defence's box check** on every cooperative variant;
6. **the camera filter** of a camera-labelled frame (:mod:`coff.eval.camera_filter`);
7. **the record**: detections, fusion diagnostics, payload bytes (:mod:`coff.eval.records`).

Detections are kept down to ``EvalConfig.cache_score_threshold``, so AP over all scores and the
0.3 / 0.5 confidence thresholds all come from that one pass.  Then :func:`evaluate_split`
summarises the records (:mod:`coff.eval.summaries`) and writes the report (:mod:`coff.eval.report`).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from coff.channel.perturb import Perturbation
from coff.data.datasets import read_ahead
from coff.data.types import CoopFrame
from coff.eval import bandwidth
from coff.eval.camera_filter import camera_filtered
from coff.eval.demo_data import read_lidars
from coff.eval.encoding import EncodedFrame, encode_detectors, encode_frame, info_dict, run_variants
from coff.eval.ground_truth import counted_gt, in_sender_maps, receiver_points
from coff.eval.protocols import TRAINED, WeightSet, build_variants, load_weight_set, paper_weights
from coff.eval.received import arm_attack, deliver_on_link, received_frames, selected_senders
from coff.eval.receiver_defence import FrameDefence
from coff.eval.parallel import FramePool, WeightLoader, WorkerSetup, resolve_workers
from coff.eval.records import KINDS, EvalConfig, ExperimentRun, FrameRecord, Showcase, Variant, scenario_kind
from coff.eval.report import write_outputs
from coff.eval.showcase import showcase
from coff.eval.summaries import summarize
from coff.fusion.config import FusionConfig
from coff.fusion.defence import DefenceConfig

LINKED = ("fcooper", "coff_noenh", "coff", "attfuse")  # the methods whose sender maps cross the link model
from coff.geometry.transforms import yaw_of
from coff.model.device import resolve_device

# The orchestrator's own functions, and the names bench/ reads from here (their homes are the stage modules).
__all__ = ["evaluate_split", "run_experiments", "process_frame",
           "EvalConfig", "FrameRecord", "KINDS", "counted_gt", "paper_weights", "summarize"]


def evaluate_split(data: Path, split: str = "test", weights: str = "fcooper", out: Path = Path("report"),
                   trained_weights: str | None = None, fusion_cfg: FusionConfig | None = None,
                   cfg: EvalConfig | None = None, device: str = "auto", max_frames: int | None = None,
                   progress: bool = True, protocol: str = "per-method", weights_dir: Path | None = None,
                   align: str | None = None, format: str = "auto", ego: int | None = None,
                   perturbation: Perturbation | None = None, defence: DefenceConfig | None = None,
                   skip_first: int = 0, workers: str | int = 1) -> tuple[dict, dict]:
    """Load the protocol's weights, run every method on ``data/split``, write metrics.json, figures, report.md.

    ``protocol`` "per-method": each method on its own weights (``weights_dir`` or the shipped ones);
    "paper": ``weights`` for every method, ``trained_weights`` as the CoFF-trained column.
    ``format`` / ``ego`` open the split as :func:`coff.data.datasets.open_dataset` does.
    ``perturbation`` changes what the receiver gets; ``defence`` (None = the default, on) checks it;
    ``skip_first`` leaves out each scenario's first frames (those without the history a delay needs).
    ``workers``: processes that share the frames (a number, or "auto": :func:`coff.eval.parallel.resolve_workers`).
    """
    from coff.data.datasets import open_dataset
    from coff.model.runtime import default_backend, default_precision

    device = resolve_device(device)
    cfg, fusion_cfg = cfg or EvalConfig(), fusion_cfg or FusionConfig()
    dataset = open_dataset(data, split, format=format, ego=ego)
    if len(dataset) == 0:
        raise FileNotFoundError(f"no frames in {Path(data) / split}")
    weight_set, weights_context = load_weight_set(protocol, weights, trained_weights, weights_dir, device, align)
    perturbation = perturbation or Perturbation()
    defence = DefenceConfig() if defence is None else defence
    frames, n = received_frames(dataset, perturbation, skip_first, max_frames)
    workers = resolve_workers(workers, device, n)
    context = {"data": str(data), "split": split, **weights_context, "device": device,
               "perturbation": perturbation.to_dict(), "defence": dataclasses.asdict(defence),
               "skip_first": skip_first, "attack_targets": perturbation.targets(), "workers": workers}
    pool = None
    if workers > 1:
        loader = WeightLoader(protocol, weights, trained_weights, weights_dir, device, align)
        setup = WorkerSetup(loader, fusion_cfg, cfg, perturbation, defence, default_backend(), default_precision(),
                            max(1, torch.get_num_threads() // workers))
        pool = FramePool(setup, workers, frame_result)
    try:
        run = run_experiments(weight_set, frames, fusion_cfg, cfg, n_frames=n, progress=progress,
                              lidar_of=read_lidars(data, split, dataset.scenarios()), perturbation=perturbation,
                              defence=defence, pool=pool)
        summary = summarize(run, cfg, fusion_cfg, context)
        return summary, write_outputs(run, summary, cfg, out, draw=pool.draw if pool else None)
    finally:
        if pool is not None:
            pool.close()


def run_experiments(weights, frames: Iterable[CoopFrame], fusion_cfg: FusionConfig | None = None,
                    cfg: EvalConfig | None = None, trained_detector=None, lidar_of: dict[str, str] | None = None,
                    n_frames: int | None = None, progress: bool = True, perturbation: Perturbation | None = None,
                    defence: DefenceConfig | None = None, pool: FramePool | None = None) -> ExperimentRun:
    """One pass over ``frames``: every variant's detections cached per frame, plus showcases.

    ``weights`` is a :class:`~coff.eval.protocols.WeightSet`, or one detector (the paper protocol,
    with ``trained_detector`` as the optional CoFF-trained column).  ``frames`` are what the
    receiver gets; ``perturbation`` adds a PGD attack inside fusion and ``defence`` (None: off)
    checks the cooperative methods (:func:`process_frame`).  A ``pool`` (:mod:`coff.eval.parallel`) runs
    the frames in its worker processes, on the weights it loaded as ``weights`` are.
    """
    fusion_cfg, cfg = fusion_cfg or FusionConfig(), cfg or EvalConfig()
    if not isinstance(weights, WeightSet):
        weights = paper_weights(weights, trained_detector)
    notes = []
    if weights.protocol == "paper" and TRAINED not in weights.method_key:
        notes.append("coff_trained: no CoFF-trained weights found, column skipped.")
    variants = build_variants(fusion_cfg, cfg, weights)
    records, showcases, shown = [], [], {}
    start = time.perf_counter()
    frames, lidar_of = read_ahead(frames), lidar_of or {}
    if pool is not None:
        results = pool.results(frames, lidar_of)
    else:
        drawn: dict[str, int] = {}
        results = (frame_result(weights, frame, variants, fusion_cfg, cfg, lidar_of.get(frame.scenario, ""),
                                perturbation, defence, drawn) for frame in frames)
    for record, show in tqdm(results, total=n_frames, desc="eval frames", disable=not progress, unit="frame"):
        records.append(record)
        if show is not None and shown.get(record.kind, 0) < cfg.showcase_per_kind:
            showcases.append(show)
            shown[record.kind] = shown.get(record.kind, 0) + 1
    if records and not any(r.n_senders for r in records):
        notes.append("No frame has a sender (single-agent data such as KITTI): every cooperative method ran on "
                     "the receiver alone, so the columns differ only by their weights.")
    return ExperimentRun(records, variants, showcases, weights.grid, time.perf_counter() - start, notes)


def frame_result(weights: WeightSet, frame: CoopFrame, variants: Sequence[Variant], fusion_cfg: FusionConfig,
                 cfg: EvalConfig, lidar: str, perturbation: Perturbation | None, defence: DefenceConfig | None,
                 drawn: dict[str, int]) -> tuple[FrameRecord, Showcase | None]:
    """:func:`process_frame`'s record, and the frame's showcase while ``drawn`` (per kind, updated) has
    fewer than ``cfg.showcase_per_kind`` of its kind."""
    record, encoded, senders = process_frame(weights, frame, variants, fusion_cfg, cfg, lidar, perturbation, defence)
    if not senders or drawn.get(record.kind, 0) >= cfg.showcase_per_kind:
        return record, None
    drawn[record.kind] = drawn.get(record.kind, 0) + 1
    key = weights.key("fcooper")
    return record, showcase(weights.detectors[key], frame, senders, encoded[key], record,
                            weights.fusion_for(key, fusion_cfg), cfg.cache_score_threshold)


def process_frame(weights: WeightSet, frame: CoopFrame, variants: Sequence[Variant], fusion_cfg: FusionConfig,
                  cfg: EvalConfig, lidar: str = "", perturbation: Perturbation | None = None,
                  defence: DefenceConfig | None = None) -> tuple[FrameRecord, dict[str, EncodedFrame], list[int]]:
    """Run every variant on one frame; returns its record, the encodings and the senders used.

    ``frame`` is already what the receiver gets (:func:`coff.channel.perturb.perturb_frame`); a PGD
    ``perturbation`` is applied here, inside fusion, and ``defence`` filters every cooperative
    variant's boxes (the undefended ones stay in ``record.undefended``).
    """
    grid = weights.grid
    # 1. which ground truth counts
    gt_boxes, gt_stats = counted_gt(frame, grid, cfg)
    record = FrameRecord(frame.scenario, scenario_kind(frame.scenario), lidar, frame.timestamp, 0, gt_boxes, gt_stats,
                         gt_receiver_points=receiver_points(frame, grid, cfg))
    # 2. what the receiver gets: the senders it uses
    senders = selected_senders(frame, fusion_cfg)
    record.gt_in_sender_map = in_sender_maps(frame, grid, cfg, senders)
    # 3. the defence's agreement gate, on the boxes late fusion decodes anyway
    late_key = weights.key("late")
    late = encode_frame(weights.detectors[late_key], frame, senders, weights.fusion_for(late_key, fusion_cfg),
                        cfg.message)
    guard = FrameDefence.for_frame(defence, senders)
    if guard is not None:
        frame, kept = guard.gate(late, frame, senders, cfg.cache_score_threshold)
        if len(kept) < len(senders) or guard.corrected:  # every method fuses the senders that agree, as corrected
            senders = kept
            late = encode_frame(weights.detectors[late_key], frame, senders, weights.fusion_for(late_key, fusion_cfg),
                                cfg.message)
    record.n_senders = len(senders)
    # 4. encode once per detector (what the receiver gets back of each sender map), a sender's attack armed
    encoded = encode_detectors(weights, frame, senders, fusion_cfg, variants, {late_key: late}, cfg.message)
    if cfg.link_mbps is not None:  # only the messages that arrive in time are fused
        record.link = deliver_on_link([encoded[k] for k in {v.weights for v in variants if v.method in LINKED}],
                                      frame, cfg)
    arm_attack(list(encoded.values()), frame, senders, perturbation)
    if guard is not None and senders:
        guard.prepare(frame, senders, grid, list(encoded.values()))
    # 5.-7. fuse and decode every variant, defend, filter to the camera, record
    for key, detector in weights.detectors.items():
        todo = [v for v in variants if v.weights == key and (v.n_senders is None or v.n_senders <= len(senders))]
        for name, (dets, infos) in run_variants(detector, encoded[key], frame, senders, todo,
                                                cfg.cache_score_threshold).items():
            if guard is not None and guard.armed and name != "ego":
                dets = guard.check(record, name, dets, encoded[key])
            record.detections[name], ignored = camera_filtered(frame, dets, cfg)
            if ignored is not None:
                record.ignored[name] = ignored
            if infos:
                record.infos[name] = [info_dict(i) for i in infos]
    if guard is not None and guard.gated and not senders:
        guard.all_gated(record)
    _record_payloads(record, weights, frame, senders, encoded, cfg)
    return record, encoded, senders


def _record_payloads(record: FrameRecord, weights: WeightSet, frame: CoopFrame, senders: Sequence[int],
                     encoded: dict[str, EncodedFrame], cfg: EvalConfig) -> None:
    """The bytes the receiver got (maps as the F-Cooper weights send them, boxes as late fusion's) and
    the senders' headings relative to the receiver."""
    late, maps = encoded[weights.key("late")], encoded[weights.key("fcooper")]
    record.payload_bytes = bandwidth.payload_bytes([len(frame.agents[i].points) for i in senders],
                                                   maps.sent_maps(),
                                                   late.agents_detected(cfg.cache_score_threshold)[1:], grid=weights.grid)
    if cfg.message:  # the real messages' bytes, of the F-Cooper weights' maps as the other map payloads
        maps.received_maps()
        record.payload_bytes["message"] = sum(maps.message_bytes)
    record.sender_yaw_deg = [float(np.degrees(yaw_of(T))) for T in late.transforms]
