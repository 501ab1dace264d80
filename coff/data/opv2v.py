"""OPV2V (and V2V4Real) dataset layout: writer and reader of cooperative frames.

Layout::

    ROOT/<split>/<scenario>/data_protocol.yaml          simulator settings
    ROOT/<split>/<scenario>/<cav_id>/<timestamp>.pcd    LiDAR points, sensor frame
    ROOT/<split>/<scenario>/<cav_id>/<timestamp>.yaml   pose, speed, surrounding vehicles

Per-agent yaml fields (OPV2V meaning): ``lidar_pose`` [x, y, z, roll, yaw, pitch] (m, degrees;
a V2V4Real 4x4 matrix is accepted too), ``true_ego_pos`` (optional), ``ego_speed`` (km/h),
``vehicles: {id: {location, center, extent, angle, speed}}`` (world frame, extent = half sizes,
angle = [roll, yaw, pitch] degrees).  coff adds ``coff_visibility: {object_id: n_points}`` (the
points this agent got on each object) and an optional ``coff_kind`` per vehicle; other readers
ignore both.  See docs/data-format.md.
"""
from __future__ import annotations

import warnings
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import yaml

from coff.data.errors import DataError
from coff.data.pcd import read_pcd, write_pcd
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.boxes import opv2v_to_world_box, world_box_to_opv2v
from coff.geometry.transforms import as_pose_matrix, matrix_to_pose

SPLITS = ("train", "validate", "test")
PROTOCOL_FILE = "data_protocol.yaml"
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_MAX_NAMED_FILES = 5  # how many skipped files a warning lists before it just counts


# ----------------------------------------------------------------------------------- writing
def write_protocol(root: Path, split: str, scenario: str, settings: dict) -> None:
    """Write ``ROOT/<split>/<scenario>/data_protocol.yaml`` with the simulator settings."""
    path = Path(root) / split / scenario / PROTOCOL_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.dump(_plain(settings), Dumper=_Dumper, sort_keys=False))


def read_protocol(root: Path, split: str, scenario: str) -> dict:
    """Read a scenario's ``data_protocol.yaml`` ({} when the file is absent)."""
    path = Path(root) / split / scenario / PROTOCOL_FILE
    return _load_yaml(path) if path.exists() else {}


def write_frame(root: Path, split: str, frame: CoopFrame) -> None:
    """Write every agent of ``frame`` as ``<cav_id>/<timestamp>.pcd`` + ``.yaml`` (OPV2V layout)."""
    ids = [a.cav_id for a in frame.agents]
    if len(set(ids)) != len(ids):
        raise ValueError(f"write_frame {frame.scenario}/{frame.timestamp}: duplicate cav ids {ids}")
    vehicles = _vehicle_entries(frame.gt)
    listed_by = _who_lists_each_object(frame)
    for agent in frame.agents:
        cav_dir = Path(root) / split / frame.scenario / str(agent.cav_id)
        cav_dir.mkdir(parents=True, exist_ok=True)
        write_pcd(cav_dir / f"{frame.timestamp}.pcd", agent.points)
        params: dict[str, Any] = {
            "lidar_pose": _floats(matrix_to_pose(agent.pose)),
            "ego_speed": float(agent.speed),
        }
        if agent.true_pose is not None:
            params["true_ego_pos"] = _floats(matrix_to_pose(agent.true_pose))
        params["vehicles"] = {oid: vehicles[oid] for oid in vehicles if agent.cav_id in listed_by[oid]}
        if agent.cav_id in frame.gt.visibility:
            counts = np.asarray(frame.gt.visibility[agent.cav_id])
            params["coff_visibility"] = {int(oid): int(n) for oid, n in zip(frame.gt.ids, counts) if n > 0}
        (cav_dir / f"{frame.timestamp}.yaml").write_text(yaml.dump(params, Dumper=_Dumper, sort_keys=False))


def _vehicle_entries(gt: GroundTruth) -> dict[int, dict]:
    """World GT boxes -> OPV2V ``vehicles`` entries keyed by object id."""
    entries = {}
    for k, (oid, box) in enumerate(zip(gt.ids, gt.boxes)):
        entry = {key: _floats(v) for key, v in world_box_to_opv2v(box).items()}
        entry["speed"] = 0.0  # GroundTruth carries no object speed
        if gt.kinds is not None:
            entry["coff_kind"] = str(gt.kinds[k])
        entries[int(oid)] = entry
    return entries


def _who_lists_each_object(frame: CoopFrame) -> dict[int, set[int]]:
    """Object id -> the cav ids whose yaml lists it.

    As in OPV2V a vehicle never lists itself but lists every other object, CAVs included.  An
    object that would then be listed nowhere (a single-agent frame with its own box in the GT) goes
    to the receiver, so that reading back always gives the GT that was written.
    """
    ids = [a.cav_id for a in frame.agents]
    listed = {}
    for oid in (int(o) for o in frame.gt.ids):
        listed[oid] = {c for c in ids if c != oid} or {ids[0]}
    return listed


# ----------------------------------------------------------------------------------- reading
class VehicleList(dict):
    """Object id -> ``{"box", "kind"}`` from one yaml, with that agent's ``visibility`` counts."""

    visibility: dict[int, int] | None = None


def read_agent(pcd_path: Path, yaml_path: Path) -> tuple[AgentObservation, dict]:
    """One CAV at one timestamp -> (observation, the vehicles its yaml lists).

    The vehicles dict maps object id -> ``{"box": (7,) world box, "kind": str | None}``; its
    ``.visibility`` attribute is the agent's ``coff_visibility`` ({object_id: n_points}, or
    ``None`` when the file has none).
    """
    pcd_path, yaml_path = Path(pcd_path), Path(yaml_path)
    params = _load_yaml(yaml_path)
    if not isinstance(params, dict):
        raise DataError(yaml_path, None, "top level must be a mapping")
    cav_id = _cav_id_of(yaml_path)
    pose = _pose_field(yaml_path, params, "lidar_pose", required=True)
    true_pose = _pose_field(yaml_path, params, "true_ego_pos", required=False)
    try:
        speed = float(params.get("ego_speed", 0.0) or 0.0)
    except (TypeError, ValueError) as err:
        raise DataError(yaml_path, "ego_speed", f"not a number: {params.get('ego_speed')!r}") from err
    points = read_pcd(pcd_path)
    if len(points) == 0:
        warnings.warn(f"{pcd_path}: empty point cloud (agent {cav_id} kept with 0 points)", stacklevel=2)
    agent = AgentObservation(cav_id=cav_id, pose=pose, points=points, speed=speed, true_pose=true_pose)
    vehicles = VehicleList(_vehicles_field(yaml_path, params))
    vehicles.visibility = _visibility_field(yaml_path, params)
    return agent, vehicles


def _load_yaml(path: Path) -> Any:
    try:
        with open(path, "rb") as f:
            return yaml.load(f, Loader=_Loader)
    except OSError as err:
        raise DataError(path, None, f"cannot read yaml: {err}") from err
    except yaml.YAMLError as err:
        raise DataError(path, None, f"invalid yaml: {err}") from err


def _cav_id_of(yaml_path: Path) -> int:
    try:
        return int(yaml_path.parent.name)
    except ValueError as err:
        raise DataError(yaml_path, None, f"parent folder {yaml_path.parent.name!r} is not an integer cav id") from err


def _pose_field(path: Path, params: dict, key: str, required: bool) -> np.ndarray | None:
    if key not in params or params[key] is None:
        if required:
            raise DataError(path, key, "missing required key")
        return None
    try:
        return as_pose_matrix(_to_float_array(params[key]))
    except (TypeError, ValueError) as err:
        raise DataError(path, key, f"bad pose: {err}") from err


def _vehicles_field(path: Path, params: dict) -> dict:
    if "vehicles" not in params:
        raise DataError(path, "vehicles", "missing required key")
    raw = params["vehicles"] or {}
    if not isinstance(raw, dict):
        raise DataError(path, "vehicles", f"must be a mapping id -> vehicle, got {type(raw).__name__}")
    out = {}
    for oid, entry in raw.items():
        where = f"vehicles.{oid}"
        if not isinstance(entry, dict):
            raise DataError(path, where, "must be a mapping")
        for key, size in (("location", 3), ("center", 3), ("extent", 3), ("angle", 3)):
            if key not in entry:
                raise DataError(path, f"{where}.{key}", "missing required key")
            try:
                values = _to_float_array(entry[key])
            except (TypeError, ValueError) as err:
                raise DataError(path, f"{where}.{key}", f"not numbers: {entry[key]!r}") from err
            if values.shape != (size,):
                raise DataError(path, f"{where}.{key}", f"expected {size} numbers, got {entry[key]!r}")
        try:
            oid = int(oid)
        except (TypeError, ValueError) as err:
            raise DataError(path, where, "object id is not an integer") from err
        box = opv2v_to_world_box(entry["location"], entry["center"], entry["extent"],
                                 _to_float_array(entry["angle"]))
        kind = entry.get("coff_kind")
        out[oid] = {"box": box, "kind": None if kind is None else str(kind)}
    return out


def _visibility_field(path: Path, params: dict) -> dict[int, int] | None:
    raw = params.get("coff_visibility")
    if raw is None:
        return {} if "coff_visibility" in params else None
    if not isinstance(raw, dict):
        raise DataError(path, "coff_visibility", "must be a mapping object_id -> n_points")
    try:
        return {int(k): int(v) for k, v in raw.items()}
    except (TypeError, ValueError) as err:
        raise DataError(path, "coff_visibility", f"ids and counts must be integers: {err}") from err


def _to_float_array(value) -> np.ndarray:
    # float() of each entry also accepts '1e-05'-style strings, which YAML 1.1 does not call floats.
    return np.array([[float(v) for v in row] if isinstance(row, (list, tuple)) else float(row)
                     for row in value], dtype=np.float64)


def merge_ground_truth(receiver_id: int, agents_vehicles: dict[int, VehicleList],
                       visible_ids: list[int]) -> GroundTruth:
    """Union of every CAV's ``vehicles`` (dedup by id, the receiver's entry wins), sorted by id.

    ``agents_vehicles`` maps cav id -> the dict :func:`read_agent` returns; ``visible_ids`` are the
    agents whose ``coff_visibility`` goes into ``GroundTruth.visibility``.
    """
    merged: dict[int, dict] = {}
    order = [receiver_id] + sorted(c for c in agents_vehicles if c != receiver_id)
    for cav_id in order:
        for oid, entry in agents_vehicles[cav_id].items():
            merged.setdefault(oid, entry)  # first writer (the receiver) wins
    ids = np.array(sorted(merged), dtype=np.int64)
    boxes = np.array([merged[i]["box"] for i in ids], dtype=np.float64).reshape(-1, 7)
    kinds = None
    if any(merged[i]["kind"] is not None for i in ids):
        kinds = [merged[i]["kind"] or "car" for i in ids]
    visibility = {}
    for cav_id in visible_ids:
        counts = agents_vehicles[cav_id].visibility
        if counts is not None:
            visibility[cav_id] = np.array([counts.get(int(i), 0) for i in ids], dtype=np.int64)
    return GroundTruth(boxes=boxes, ids=ids, visibility=visibility, kinds=kinds)


def _sort_key(name: str):
    return (0, int(name), name) if name.lstrip("-").isdigit() else (1, 0, name)


class OPV2VDataset:
    """Cooperative frames of one split of an OPV2V-layout root; ``agents[0]`` is the receiver.

    The receiver is the smallest cav id.  Only timestamps present (pcd and yaml) for every CAV of a
    scenario are frames; files of other timestamps are skipped with a warning naming them.
    ``max_senders`` keeps the nearest senders to the receiver (the GT still merges every CAV's
    ``vehicles`` list, so it does not depend on ``max_senders``).  ``on_error="skip"`` drops a
    sender whose files are bad (warning) and makes iteration skip frames whose receiver is bad;
    ``"raise"`` raises :class:`DataError`.
    """

    def __init__(self, root: str | Path, split: str, max_senders: int | None = None, on_error: str = "raise"):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        if max_senders is not None and max_senders < 0:
            raise ValueError(f"max_senders must be >= 0, got {max_senders}")
        self.root, self.split = Path(root), split
        self.max_senders, self.on_error = max_senders, on_error
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise DataError(self.split_dir, None, f"split folder {split!r} not found under {self.root}")
        self._cavs: dict[str, list[int]] = {}
        self._timestamps: dict[str, list[str]] = {}
        for scenario in sorted(p.name for p in self.split_dir.iterdir() if p.is_dir()):
            self._index_scenario(scenario)
        self._frames = [(s, t) for s in self._timestamps for t in self._timestamps[s]]

    def _index_scenario(self, scenario: str) -> None:
        scenario_dir = self.split_dir / scenario
        cav_dirs = sorted((p for p in scenario_dir.iterdir() if p.is_dir() and p.name.lstrip("-").isdigit()),
                          key=lambda p: int(p.name))
        if not cav_dirs:
            warnings.warn(f"{scenario_dir}: no cav folders, scenario skipped", stacklevel=3)
            return
        stamps = {}
        for cav_dir in cav_dirs:
            yamls = {p.stem for p in cav_dir.glob("*.yaml")}
            pcds = {p.stem for p in cav_dir.glob("*.pcd")}
            stamps[int(cav_dir.name)] = yamls | pcds, yamls & pcds
        common = set.intersection(*(complete for _, complete in stamps.values()))
        skipped = []
        for cav_id, (seen, _) in stamps.items():
            for stamp in sorted(seen - common, key=_sort_key):
                for suffix in (".pcd", ".yaml"):
                    if (scenario_dir / str(cav_id) / f"{stamp}{suffix}").exists():
                        skipped.append(str(scenario_dir / str(cav_id) / f"{stamp}{suffix}"))
        if skipped:
            named = ", ".join(skipped[:_MAX_NAMED_FILES])
            more = f" and {len(skipped) - _MAX_NAMED_FILES} more" if len(skipped) > _MAX_NAMED_FILES else ""
            warnings.warn(f"{scenario_dir}: skipped {len(skipped)} files whose timestamp is not present "
                          f"(pcd and yaml) for every CAV: {named}{more}", stacklevel=3)
        self._cavs[scenario] = sorted(stamps)
        self._timestamps[scenario] = sorted(common, key=_sort_key)

    def scenarios(self) -> list[str]:
        """Scenario names with at least one cav folder, sorted."""
        return list(self._timestamps)

    def timestamps(self, scenario: str) -> list[str]:
        """Frame timestamps of ``scenario`` (those complete for every CAV), in time order."""
        if scenario not in self._timestamps:
            raise KeyError(f"unknown scenario {scenario!r}; have {self.scenarios()}")
        return list(self._timestamps[scenario])

    def cav_ids(self, scenario: str) -> list[int]:
        """The CAV ids of ``scenario``, smallest (the receiver) first."""
        return list(self._cavs[scenario])

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, i: int) -> CoopFrame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        return self.frame(*self._frames[i])

    def __iter__(self) -> Iterator[CoopFrame]:
        for scenario, stamp in self._frames:
            try:
                yield self.frame(scenario, stamp)
            except DataError as err:
                if self.on_error == "raise":
                    raise
                warnings.warn(f"skipped frame {scenario}/{stamp}: {err}", stacklevel=2)

    def frame(self, scenario: str, timestamp: str) -> CoopFrame:
        """Read one cooperative frame: receiver first, then senders by cav id."""
        cav_ids = self.cav_ids(scenario)
        scenario_dir = self.split_dir / scenario
        agents, vehicles = {}, {}
        for cav_id in cav_ids:
            base = scenario_dir / str(cav_id) / timestamp
            try:
                agents[cav_id], vehicles[cav_id] = read_agent(base.with_suffix(".pcd"), base.with_suffix(".yaml"))
            except DataError as err:
                if self.on_error == "raise" or cav_id == cav_ids[0]:
                    raise
                warnings.warn(f"dropped sender {cav_id} from {scenario}/{timestamp}: {err}", stacklevel=2)
        receiver = agents[cav_ids[0]]
        senders = self._choose_senders(receiver, [agents[c] for c in cav_ids[1:] if c in agents])
        chosen = [receiver] + senders
        gt = merge_ground_truth(receiver.cav_id, vehicles, [a.cav_id for a in chosen])
        return CoopFrame(scenario=scenario, timestamp=timestamp, agents=chosen, gt=gt)

    def _choose_senders(self, receiver: AgentObservation, senders: list[AgentObservation]) -> list[AgentObservation]:
        if self.max_senders is None or len(senders) <= self.max_senders:
            return senders
        distance = [np.linalg.norm(s.pose[:2, 3] - receiver.pose[:2, 3]) for s in senders]
        keep = sorted(np.argsort(distance, kind="stable")[:self.max_senders])
        return [senders[k] for k in keep]


# ----------------------------------------------------------------------------------- helpers
def _floats(values) -> list[float]:
    """Python floats (float64 repr in YAML, exact on read-back)."""
    return [float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)]


def _plain(value):
    """Settings -> YAML-safe builtins (numpy scalars/arrays, tuples, paths)."""
    if isinstance(value, dict):
        return {str(k) if not isinstance(k, (int, str)) else k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if is_dataclass(value) and not isinstance(value, type):
        return _plain(asdict(value))
    return value
