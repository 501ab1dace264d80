"""OPV2V-layout datasets (OPV2V, V2XSet, V2V4Real): writer and reader of cooperative frames.

Layout::

    ROOT/<split>/<scenario>/data_protocol.yaml             simulator settings
    ROOT/<split>/<scenario>/coff_gt_<timestamp>.yaml       coff only: the full GT and visibility
    ROOT/<split>/<scenario>/<cav_id>/<timestamp>.pcd       LiDAR points, sensor frame
    ROOT/<split>/<scenario>/<cav_id>/<timestamp>.yaml      pose, speed, the vehicles it sees

Per-agent yaml fields: ``lidar_pose`` (OPV2V/V2XSet: [x, y, z, roll, yaw, pitch] in m and degrees;
V2V4Real: the 4x4 matrix), ``true_ego_pos`` (optional), ``ego_speed`` (km/h), ``vehicles: {id:
{location, center, extent, angle, speed}}`` (extent = half sizes, angle = [roll, yaw, pitch]
degrees).  OPV2V and V2XSet give ``vehicles`` in the world frame; V2V4Real in that vehicle's own
LiDAR frame, with ``ass_id`` (the same car seen by two vehicles) and ``obj_type``.  V2V4Real's
numbers are pickled numpy objects, read by the restricted loader of :mod:`coff.data.numpy_yaml`.
The receiver is chosen as OpenCOOD does (:func:`opencood_cav_order`).  See docs/data-format.md.
"""
from __future__ import annotations

import warnings
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence, Union

import numpy as np
import yaml

from coff.data.errors import DataError
from coff.data.numpy_yaml import load_yaml_file
from coff.data.pcd import read_pcd, write_pcd
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.boxes import opv2v_to_world_box, points_in_boxes, transform_boxes, world_box_to_opv2v
from coff.geometry.transforms import as_pose_matrix, matrix_to_pose

SPLITS = ("train", "validate", "test")
PROTOCOL_FILE = "data_protocol.yaml"
GT_FILE = "coff_gt_{timestamp}.yaml"  # beside data_protocol.yaml: OpenCOOD reads only cav folders
FLAVOURS = ("auto", "opv2v", "v2v4real")  # how ``vehicles`` is read: world frame, or the CAV's LiDAR frame
NON_VEHICLE_TYPES = ("Pedestrian", "Cyclist", "Bicycle", "Motorcycle", "Scooter")  # V2V4Real obj_type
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
    return load_yaml_file(path) if path.exists() else {}


def write_frame(root: Path, split: str, frame: CoopFrame) -> None:
    """Write every agent of ``frame`` as ``<cav_id>/<timestamp>.pcd`` + ``.yaml`` (OPV2V layout).

    As in OPV2V, an agent's ``vehicles`` lists the objects with >= 1 of its LiDAR points (never
    itself), so other tools score only what that agent could see.  The full GT, with every agent's
    point counts, goes to the scenario's ``coff_gt_<timestamp>.yaml``, which coff reads back.
    """
    ids = [a.cav_id for a in frame.agents]
    if len(set(ids)) != len(ids):
        raise ValueError(f"write_frame {frame.scenario}/{frame.timestamp}: duplicate cav ids {ids}")
    vehicles = _vehicle_entries(frame.gt)
    scenario_dir = Path(root) / split / frame.scenario
    for agent in frame.agents:
        cav_dir = scenario_dir / str(agent.cav_id)
        cav_dir.mkdir(parents=True, exist_ok=True)
        write_pcd(cav_dir / f"{frame.timestamp}.pcd", agent.points)
        params: dict[str, Any] = {
            "lidar_pose": _floats(matrix_to_pose(agent.pose)),
            "ego_speed": float(agent.speed),
        }
        if agent.true_pose is not None:
            params["true_ego_pos"] = _floats(matrix_to_pose(agent.true_pose))
        seen = _points_on_objects(frame, agent)
        params["vehicles"] = {int(oid): vehicles[int(oid)] for oid, n in zip(frame.gt.ids, seen)
                              if n > 0 and oid != agent.cav_id}
        _dump(params, cav_dir / f"{frame.timestamp}.yaml")
    visibility = {int(c): {int(o): int(n) for o, n in zip(frame.gt.ids, counts) if n > 0}
                  for c, counts in frame.gt.visibility.items()}
    _dump({"vehicles": vehicles, "visibility": visibility}, scenario_dir / GT_FILE.format(timestamp=frame.timestamp))


def _dump(doc: dict, path: Path) -> None:
    path.write_text(yaml.dump(doc, Dumper=_Dumper, sort_keys=False))


def _points_on_objects(frame: CoopFrame, agent: AgentObservation) -> np.ndarray:
    """(N,) the agent's points on each GT object: the simulator's counts, else counted in its cloud."""
    if agent.cav_id in frame.gt.visibility:
        return np.asarray(frame.gt.visibility[agent.cav_id])
    return points_in_boxes(agent.points, frame.gt.in_sensor_frame(agent.pose)).sum(axis=1)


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


# ----------------------------------------------------------------------------------- reading
ObjectKey = Union[int, tuple]  # an object id, or (cav_id, id) for a V2V4Real object with no ass_id


def read_agent(pcd_path: Path, yaml_path: Path, flavour: str = "auto") -> tuple[AgentObservation, dict]:
    """One CAV at one timestamp -> (observation, the vehicles its yaml lists).

    The vehicles dict maps an object key -> ``{"box": (7,) world box, "kind": str | None}``.  The
    key is the object id, except for V2V4Real, whose ids are per vehicle: there it is ``ass_id``
    (shared by the vehicles that labelled the same car), or ``(cav_id, id)`` when ``ass_id`` is
    absent or -1.  ``flavour`` says in which frame ``vehicles`` is (:func:`vehicles_in_lidar_frame`).
    """
    pcd_path, yaml_path = Path(pcd_path), Path(yaml_path)
    params = load_yaml_file(yaml_path)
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
    lidar_frame = vehicles_in_lidar_frame(params, flavour)
    return agent, _vehicles_field(yaml_path, params, agent if lidar_frame else None)


def vehicles_in_lidar_frame(params: dict, flavour: str) -> bool:
    """Whether ``vehicles`` is in the CAV's LiDAR frame (V2V4Real) rather than the world (OPV2V).

    ``auto`` decides by the pose: only V2V4Real stores ``lidar_pose`` as a 4x4 matrix.
    """
    if flavour not in FLAVOURS:
        raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
    if flavour != "auto":
        return flavour == "v2v4real"
    return np.shape(params.get("lidar_pose")) in ((4, 4), (16,))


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


def _vehicles_field(path: Path, params: dict, lidar_of: AgentObservation | None) -> dict:
    """``vehicles`` -> {key: {"box", "kind"}} in the world frame; ``lidar_of``: the CAV whose frame they are in."""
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
        if str(entry.get("obj_type", "")) in NON_VEHICLE_TYPES:
            continue  # V2V4Real labels a few pedestrians; coff detects vehicles, as V2V4Real's benchmark
        values = {key: _numbers(path, f"{where}.{key}", entry, key, 3)
                  for key in ("location", "center", "extent", "angle")}
        try:
            oid = int(oid)
        except (TypeError, ValueError) as err:
            raise DataError(path, where, "object id is not an integer") from err
        box = opv2v_to_world_box(values["location"], values["center"], values["extent"], values["angle"])
        key: ObjectKey = oid
        if lidar_of is not None:
            box = transform_boxes(box[None], lidar_of.pose)[0]
            key = _association_key(path, where, entry, lidar_of.cav_id, oid)
        kind = entry.get("coff_kind", entry.get("obj_type"))
        out[key] = {"box": box, "kind": None if kind is None else str(kind).lower()}
    return out


def _numbers(path: Path, where: str, entry: dict, key: str, size: int) -> np.ndarray:
    if key not in entry:
        raise DataError(path, where, "missing required key")
    try:
        values = _to_float_array(entry[key])
    except (TypeError, ValueError) as err:
        raise DataError(path, where, f"not numbers: {entry[key]!r}") from err
    if values.shape != (size,):
        raise DataError(path, where, f"expected {size} numbers, got {entry[key]!r}")
    return values


def _association_key(path: Path, where: str, entry: dict, cav_id: int, oid: int) -> ObjectKey:
    ass_id = entry.get("ass_id")
    try:
        ass_id = -1 if ass_id is None else int(ass_id)
    except (TypeError, ValueError) as err:
        raise DataError(path, f"{where}.ass_id", f"not an integer: {ass_id!r}") from err
    return ass_id if ass_id >= 0 else (cav_id, oid)


def _to_float_array(value) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value.astype(np.float64)
    # float() of each entry also accepts '1e-05'-style strings, which YAML 1.1 does not call floats.
    return np.array([[float(v) for v in row] if isinstance(row, (list, tuple, np.ndarray)) else float(row)
                     for row in value], dtype=np.float64)


def merge_ground_truth(agents_vehicles: dict[int, dict], order: Sequence[int]) -> GroundTruth:
    """Union of every CAV's ``vehicles`` (dedup by key; the first CAV of ``order`` wins), sorted by id.

    ``agents_vehicles`` maps cav id -> the dict :func:`read_agent` returns; ``order`` starts with the
    receiver.  Keys that are not ids (V2V4Real objects with no ``ass_id``) get fresh ids above the
    largest one, in CAV order.  No visibility: the files carry none, so evaluation counts points.
    """
    merged: dict[ObjectKey, dict] = {}
    for cav_id in order:
        for key, entry in agents_vehicles.get(cav_id, {}).items():
            merged.setdefault(key, entry)
    ids_of = {k: k for k in merged if isinstance(k, int)}
    fresh = max(ids_of.values(), default=-1) + 1
    for k in (k for k in merged if not isinstance(k, int)):
        ids_of[k], fresh = fresh, fresh + 1
    keys = sorted(merged, key=ids_of.get)
    boxes = np.array([merged[k]["box"] for k in keys], dtype=np.float64).reshape(-1, 7)
    kinds = [merged[k]["kind"] or "car" for k in keys] if any(merged[k]["kind"] for k in keys) else None
    return GroundTruth(boxes=boxes, ids=np.array([ids_of[k] for k in keys], dtype=np.int64), kinds=kinds)


def read_ground_truth_file(path: Path, agents: Sequence[int]) -> GroundTruth:
    """A ``coff_gt_<timestamp>.yaml`` -> the full GT, with the visibility of ``agents``."""
    doc = load_yaml_file(path)
    if not isinstance(doc, dict):
        raise DataError(path, None, "top level must be a mapping")
    merged = merge_ground_truth({0: _vehicles_field(path, doc, None)}, [0])
    raw = doc.get("visibility") or {}
    if not isinstance(raw, dict):
        raise DataError(path, "visibility", "must be a mapping cav_id -> {object_id: n_points}")
    visibility = {}
    for cav_id in agents:
        counts = raw.get(cav_id)
        if counts is None:
            continue
        try:
            counts = {int(k): int(v) for k, v in counts.items()}
        except (AttributeError, TypeError, ValueError) as err:
            raise DataError(path, f"visibility.{cav_id}", f"ids and counts must be integers: {err}") from err
        visibility[cav_id] = np.array([counts.get(int(i), 0) for i in merged.ids], dtype=np.int64)
    return GroundTruth(boxes=merged.boxes, ids=merged.ids, visibility=visibility, kinds=merged.kinds)


def opencood_cav_order(names: Sequence[str]) -> list[str]:
    """CAV folder names in OpenCOOD's order; the first is the receiver.

    OpenCOOD sorts the folder names as strings (so ``99`` comes after ``164``) and moves a roadside
    unit (V2XSet: a negative id) from the front to the end.  With several roadside units OpenCOOD
    would make the second one the receiver; coff puts them all last, so a vehicle always receives.
    """
    return sorted(n for n in names if not n.startswith("-")) + sorted(n for n in names if n.startswith("-"))


def _is_cav_name(name: str) -> bool:
    return name.lstrip("-").isdigit() and name.count("-") <= 1


def _sort_key(name: str):
    return (0, int(name), name) if name.lstrip("-").isdigit() else (1, 0, name)


class OPV2VDataset:
    """Cooperative frames of one split of an OPV2V-layout root (OPV2V, V2XSet, V2V4Real).

    ``agents[0]`` is the receiver: ``ego`` when given, else OpenCOOD's choice
    (:func:`opencood_cav_order`); the senders follow in that order.  Only timestamps present (pcd
    and yaml) for every CAV of a scenario are frames; files of other timestamps are skipped with a
    warning naming them, and so are folders whose name is not an integer cav id.  ``max_senders``
    keeps the nearest senders to the receiver.  The GT is the scenario's ``coff_gt_<t>.yaml`` when
    coff wrote one, else the union of every CAV's ``vehicles`` (also CAVs beyond ``max_senders``).
    ``flavour`` says how ``vehicles`` is read (see :func:`vehicles_in_lidar_frame`).
    ``on_error="skip"`` drops a sender whose files are bad (warning) and makes iteration skip frames
    whose receiver is bad; ``"raise"`` raises :class:`DataError`.
    """

    def __init__(self, root: str | Path, split: str, max_senders: int | None = None, on_error: str = "raise",
                 ego: int | None = None, flavour: str = "auto"):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        if max_senders is not None and max_senders < 0:
            raise ValueError(f"max_senders must be >= 0, got {max_senders}")
        if flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
        self.root, self.split = Path(root), split
        self.max_senders, self.on_error, self.ego, self.flavour = max_senders, on_error, ego, flavour
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise DataError(self.split_dir, None, f"split folder {split!r} not found under {self.root}")
        self._cavs: dict[str, list[tuple[int, str]]] = {}  # scenario -> (cav id, folder name), receiver first
        self._timestamps: dict[str, list[str]] = {}
        # Hidden folders are not scenarios (coff simulate writes into ".<name>.partial" first).
        for scenario in sorted(p.name for p in self.split_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            self._index_scenario(scenario)
        if ego is not None and not self._timestamps:
            raise ValueError(f"--ego {ego}: no scenario under {self.split_dir} has a cav folder {ego}")
        self._frames = [(s, t) for s in self._timestamps for t in self._timestamps[s]]

    def _cav_folders(self, scenario_dir: Path) -> list[str] | None:
        folders = [p.name for p in scenario_dir.iterdir() if p.is_dir()]
        others = sorted(n for n in folders if not _is_cav_name(n))
        if others:
            warnings.warn(f"{scenario_dir}: ignored {len(others)} folders whose name is not an integer cav id: "
                          f"{', '.join(others[:_MAX_NAMED_FILES])}", stacklevel=4)
        names = opencood_cav_order([n for n in folders if _is_cav_name(n)])
        if not names:
            warnings.warn(f"{scenario_dir}: no cav folders, scenario skipped", stacklevel=4)
            return None
        if self.ego is None:
            return names
        chosen = [n for n in names if int(n) == self.ego]
        if not chosen:
            warnings.warn(f"{scenario_dir}: no cav folder {self.ego} (--ego), scenario skipped", stacklevel=4)
            return None
        return chosen + [n for n in names if n != chosen[0]]

    def _index_scenario(self, scenario: str) -> None:
        scenario_dir = self.split_dir / scenario
        names = self._cav_folders(scenario_dir)
        if names is None:
            return
        stamps = {}
        for name in names:
            yamls = {p.stem for p in (scenario_dir / name).glob("*.yaml")}
            pcds = {p.stem for p in (scenario_dir / name).glob("*.pcd")}
            stamps[name] = yamls | pcds, yamls & pcds
        common = set.intersection(*(complete for _, complete in stamps.values()))
        skipped = []
        for name, (seen, _) in stamps.items():
            for stamp in sorted(seen - common, key=_sort_key):
                for suffix in (".pcd", ".yaml"):
                    if (scenario_dir / name / f"{stamp}{suffix}").exists():
                        skipped.append(str(scenario_dir / name / f"{stamp}{suffix}"))
        if skipped:
            named = ", ".join(skipped[:_MAX_NAMED_FILES])
            more = f" and {len(skipped) - _MAX_NAMED_FILES} more" if len(skipped) > _MAX_NAMED_FILES else ""
            warnings.warn(f"{scenario_dir}: skipped {len(skipped)} files whose timestamp is not present "
                          f"(pcd and yaml) for every CAV: {named}{more}", stacklevel=3)
        self._cavs[scenario] = [(int(n), n) for n in names]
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
        """The CAV ids of ``scenario``, the receiver first, then the senders in OpenCOOD's order."""
        return [cav_id for cav_id, _ in self._cavs[scenario]]

    def __len__(self) -> int:
        return len(self._frames)

    def frame_id(self, i: int) -> tuple[str, str]:
        """(scenario, timestamp) of frame ``i``."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        return self._frames[i]

    def __getitem__(self, i: int) -> CoopFrame:
        return self.frame(*self.frame_id(i))

    def __iter__(self) -> Iterator[CoopFrame]:
        for scenario, stamp in self._frames:
            try:
                yield self.frame(scenario, stamp)
            except DataError as err:
                if self.on_error == "raise":
                    raise
                warnings.warn(f"skipped frame {scenario}/{stamp}: {err}", stacklevel=2)

    def agent(self, scenario: str, cav_id: int, timestamp: str) -> AgentObservation:
        """Read one CAV's observation at one timestamp (what a V2V node replays)."""
        name = dict(self._cavs[scenario]).get(cav_id)
        if name is None:
            raise ValueError(f"cav {cav_id} is not in scenario {scenario!r} (cavs: {self.cav_ids(scenario)})")
        base = self.split_dir / scenario / name / timestamp
        return read_agent(base.with_suffix(".pcd"), base.with_suffix(".yaml"), self.flavour)[0]

    def frame(self, scenario: str, timestamp: str) -> CoopFrame:
        """Read one cooperative frame: the receiver first, then the senders."""
        cavs = self._cavs[scenario]
        scenario_dir = self.split_dir / scenario
        agents, vehicles = {}, {}
        for k, (cav_id, name) in enumerate(cavs):
            base = scenario_dir / name / timestamp
            try:
                agents[cav_id], vehicles[cav_id] = read_agent(base.with_suffix(".pcd"), base.with_suffix(".yaml"),
                                                              self.flavour)
            except DataError as err:
                if self.on_error == "raise" or k == 0:
                    raise
                warnings.warn(f"dropped sender {cav_id} from {scenario}/{timestamp}: {err}", stacklevel=2)
        order = [cav_id for cav_id, _ in cavs]
        receiver = agents[order[0]]
        chosen = [receiver] + self._choose_senders(receiver, [agents[c] for c in order[1:] if c in agents])
        gt_file = scenario_dir / GT_FILE.format(timestamp=timestamp)
        if gt_file.exists():
            gt = read_ground_truth_file(gt_file, [a.cav_id for a in chosen])
        else:
            gt = merge_ground_truth(vehicles, order)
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
