"""Turn a scene layout into a sequence of cooperative frames: one LiDAR sweep per agent at 10 Hz.

Ground truth of a frame = every vehicle except the receiver (so the senders are GT objects too,
as OPV2V lists the other CAVs in ``vehicles``), boxes in the world frame, with the number of
points each agent got on each object in ``GroundTruth.visibility``.

Mixed sensors: the receiver (agents[0], the smallest cav id) scans with ``SimConfig.lidar`` and
every sender with ``SimConfig.sender_lidar`` (None: the same model).  The layout, the traffic and
every random stream depend on the receiver's model only, so setting ``sender_lidar`` changes the
senders' scans (and their ``visibility`` counts) and nothing else: the receiver's cloud and the GT
boxes, ids and kinds stay bit-identical.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import yaml

from coff.data.errors import DataError, build_dataclass
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.conventions import FRAME_RATE_HZ
from coff.geometry.transforms import pose_to_matrix
from coff.sim.lidar import LidarModel
from coff.sim.raycast import RayGrid, Scan, World, cast_scan
from coff.sim.scenes import SCENARIOS, LayoutParams, Scene, build_scene
from coff.sim.style import SceneStyle, sample_style
from coff.sim.terrain import Terrain
from coff.sim.world import dress, ground_z, make_world

SPLITS = ("train", "validate", "test")
WORLDS = ("realistic", "clean")
MOVER_REACH = 150.0  # metres: movers farther than this from every agent are not meshed (> any max_range)
SIM_VERSION = 2  # 2: triangle meshes, Embree, sensor physics, clutter, domain randomisation


@dataclass
class SimConfig:
    """One simulated scenario: layout, LiDAR(s), agents, length, seed and noise overrides.

    ``lidar`` is the receiver's LiDAR, ``sender_lidar`` every sender's (None: ``lidar``).  The
    overrides (``mount_height`` and the noise fields) apply to both models.
    """

    scenario: str = "intersection"  # multilane | intersection | parking
    lidar: str = "vlp16"  # built-in model name or a YAML path; the receiver's (and the senders' by default)
    n_senders: int = 2
    n_frames: int = 5
    sender_distance: tuple[float, float] = (10.0, 60.0)  # metres from the receiver at the first frame
    seed: int = 0
    index: int = 0  # scenario number within a run (k)
    split: str = "train"  # part of the random stream, so train and test never share scenes
    first_timestamp: int = 68
    timestamp_step: int = 2  # OPV2V saves every other 20 Hz tick: 000068, 000070, ...
    traffic_density: float = 1.0
    mount_height: float | None = None  # None: the LiDAR model's
    range_noise: float | None = None
    dropout: float | None = None
    intensity_noise: float | None = None
    sender_lidar: str | None = None  # the senders' LiDAR (built-in name or YAML path); None: ``lidar``
    world: str = "realistic"  # realistic: clutter, terrain, sensor physics, randomised per scene; clean: none
    name: str = field(init=False)  # scenario folder name, e.g. intersection_7_000 (the same whatever the LiDARs)
    lidar_model: LidarModel = field(init=False, repr=False)  # the receiver's
    sender_lidar_model: LidarModel = field(init=False, repr=False)  # the senders' (``lidar_model`` when None)

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(f"SimConfig.scenario: {self.scenario!r} is not one of {SCENARIOS}")
        if self.split not in SPLITS:
            raise ValueError(f"SimConfig.split: {self.split!r} is not one of {SPLITS}")
        if self.world not in WORLDS:
            raise ValueError(f"SimConfig.world: {self.world!r} is not one of {WORLDS}")
        if self.n_senders < 0 or self.n_frames < 1:
            raise ValueError("SimConfig: need n_senders >= 0 and n_frames >= 1")
        lo, hi = (float(v) for v in self.sender_distance)
        if not 0 < lo <= hi:
            raise ValueError(f"SimConfig.sender_distance: need 0 < min <= max, got {self.sender_distance}")
        self.sender_distance = (lo, hi)
        self.name = f"{self.scenario}_{self.seed}_{self.index:03d}"
        overrides = {k: getattr(self, k) for k in ("mount_height", "range_noise", "dropout", "intensity_noise")
                     if getattr(self, k) is not None}

        def load(name_or_path: str) -> LidarModel:
            model = LidarModel.load(name_or_path)
            return dataclasses.replace(model, **overrides) if overrides else model

        self.lidar_model = load(self.lidar)
        self.sender_lidar_model = self.lidar_model if self.sender_lidar is None else load(self.sender_lidar)

    def agent_lidar(self, k: int) -> LidarModel:
        """The LiDAR model of agent ``k`` (0: the receiver, which uses ``lidar``; senders ``sender_lidar``)."""
        return self.lidar_model if k == 0 else self.sender_lidar_model

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        d["sender_distance"] = list(self.sender_distance)
        if d["world"] == "realistic":
            del d["world"]  # the default is left out, as sender_lidar below
        if d["sender_lidar"] is None:
            # Unset, it is left out, so a one-LiDAR config's dict (and data_protocol.yaml) is what it was
            # before mixed sensors existed and reuse checks that compare it still match.
            del d["sender_lidar"]
        return d

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> "SimConfig":
        """Read a config YAML (keys = this class's fields); ``overrides`` win over the file."""
        path = Path(path)
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise DataError(path, None, f"cannot read simulator config: {err}") from err
        if not isinstance(raw, dict):
            raise DataError(path, None, "simulator config must be a mapping")
        return build_dataclass(cls, {**raw, **overrides}, path)

    def settings(self) -> dict:
        """What data_protocol.yaml records about how the scenario was made.

        ``lidar_model`` is the receiver's LiDAR; with ``sender_lidar`` set, ``sender_lidar_model``
        records the senders' (the key is absent when every agent has ``lidar_model``).
        """
        settings = {
            "simulator": "coff.sim", "version": SIM_VERSION, "frame_rate_hz": FRAME_RATE_HZ,
            "config": self.to_dict(), "lidar_model": self.lidar_model.to_dict(),
        }
        if self.sender_lidar is not None:
            settings["sender_lidar_model"] = self.sender_lidar_model.to_dict()
        settings["ground_truth"] = "all vehicles except the receiver (senders included), world frame"
        return settings

    def timestamp(self, frame: int) -> str:
        return f"{self.first_timestamp + self.timestamp_step * frame:06d}"

    def rng(self, *stream: int) -> np.random.Generator:
        """A generator for one stream of this scenario.

        0: layout; 1, frame, agent: sensor noise; 2: dressing (clutter, façades); 3: style.
        """
        return np.random.default_rng([self.seed, SPLITS.index(self.split), self.index, *stream])


def build_scenario(cfg: SimConfig) -> Scene:
    """The layout of ``cfg``'s scenario (same seed, same scene).

    Agents' roofs are capped below the receiver's LiDAR only (``lidar_model``), never the senders',
    so ``sender_lidar`` cannot change the layout.  A sender LiDAR mounted lower than that cap may sit
    below its own roof; its scan is still right, as an agent never sees its own body.
    """
    params = LayoutParams(n_senders=cfg.n_senders, sender_distance=cfg.sender_distance,
                          agent_max_height=min(1.65, cfg.lidar_model.mount_height - 0.2),
                          traffic_density=cfg.traffic_density)
    return build_scene(cfg.scenario, cfg.rng(0), params)


@dataclass
class Simulation:
    """A scenario ready to render: its layout, style, terrain, meshes and each agent's rays."""

    cfg: SimConfig
    scene: Scene
    style: SceneStyle
    terrain: Terrain
    world: World
    grid: RayGrid  # the receiver's
    sender_grid: RayGrid


def _unit_grid(model: LidarModel, style: SceneStyle) -> RayGrid:
    unit = style.lidar(model)
    offsets = None if style.elevation_offsets_deg is None else np.resize(style.elevation_offsets_deg, model.n_beams)
    return RayGrid(unit, offsets)


def prepare(cfg: SimConfig, scene: Scene | None = None) -> Simulation:
    """Dress ``cfg``'s layout (or ``scene``) and build its meshes and rays."""
    scene = build_scenario(cfg) if scene is None else scene
    style = sample_style(cfg.rng(3), cfg.lidar_model.n_beams, cfg.world == "realistic")
    if cfg.dropout is not None:  # an explicit --dropout wins over the style's draw (None: the model's)
        style = dataclasses.replace(style, dropout=None)
    dressing = dress(cfg.rng(2), scene.roads, scene.static, scene.strips, scene.parked, style,
                     lot=scene.kind == "parking")
    # One reach for every LiDAR: which movers are meshed must not depend on the senders' model, or
    # ties between touching triangles could go another way in the receiver's scan.
    world = make_world(dressing, scene.traffic, style, scene.agents, MOVER_REACH)
    grid = _unit_grid(cfg.lidar_model, style)
    sender_grid = grid if cfg.sender_lidar_model is cfg.lidar_model else \
        _unit_grid(cfg.sender_lidar_model, style)
    return Simulation(cfg, scene, style, dressing.terrain, world, grid, sender_grid)


def sensor_pose(x: float, y: float, yaw: float, height: float) -> np.ndarray:
    """4x4 sensor->world pose of a level LiDAR at height ``height`` (world z) above ground point (x, y)."""
    return pose_to_matrix([x, y, height, 0.0, np.degrees(yaw), 0.0])


def _points_per_object(owner: np.ndarray, ids: np.ndarray, lookup: np.ndarray) -> np.ndarray:
    """(N,) number of returns whose owner is each of ``ids``."""
    hit = owner[owner >= 0]
    index = lookup[hit]
    return np.bincount(index[index >= 0], minlength=len(ids)).astype(np.int64)


def agent_pose(sim: Simulation, agent, t: float, mount_height: float) -> np.ndarray:
    """The agent's LiDAR pose at time ``t``: level, ``mount_height`` above the terrain under it."""
    x, y, yaw, _ = agent.state(t)
    return sensor_pose(x, y, yaw, float(sim.terrain.height(np.array(x), np.array(y))) + mount_height)


def render_frame(sim: Simulation, frame: int) -> tuple[CoopFrame, list[Scan]]:
    """One cooperative frame at ``frame`` / 10 Hz, plus each agent's labelled scan (for tests and stats).

    Each agent's LiDAR sits at its own grid's mount height; its sweep moves with it.
    """
    cfg, scene = sim.cfg, sim.scene
    t = frame / FRAME_RATE_HZ
    receiver = scene.agents[0]
    gt_vehicles = [v for v in scene.vehicles if v.vid != receiver.vid]
    ids = np.array([v.vid for v in gt_vehicles], dtype=np.int64)
    z = ground_z(sim.terrain, gt_vehicles, t)
    boxes = np.stack([v.world_box(t, g) for v, g in zip(gt_vehicles, z)]) if gt_vehicles else np.zeros((0, 7))
    lookup = np.full(max(v.vid for v in scene.vehicles) + 1, -1, dtype=np.int64)
    lookup[ids] = np.arange(len(ids))
    agents, scans, visibility = [], [], {}
    for k, agent in enumerate(scene.agents):
        rays = sim.grid if k == 0 else sim.sender_grid
        mount = rays.lidar.mount_height
        pose = agent_pose(sim, agent, t, mount)
        scan = cast_scan(rays, sim.world, pose, cfg.rng(1, frame, k), exclude_owner=agent.vid, t=t,
                         pose_at=lambda dt, a=agent: agent_pose(sim, a, t + dt, mount))
        scans.append(scan)
        visibility[agent.vid] = _points_per_object(scan.owner, ids, lookup)
        agents.append(AgentObservation(cav_id=agent.vid, pose=pose, points=scan.points,
                                       speed=agent.state(t)[3] * 3.6, true_pose=pose.copy()))
    gt = GroundTruth(boxes=boxes, ids=ids, visibility=visibility, kinds=[v.kind for v in gt_vehicles])
    return CoopFrame(scenario=cfg.name, timestamp=cfg.timestamp(frame), agents=agents, gt=gt), scans


def simulate_scenario(cfg: SimConfig) -> Iterator[CoopFrame]:
    """Yield ``cfg.n_frames`` cooperative frames of one scenario; receiver = agents[0], smallest cav_id."""
    sim = prepare(cfg)
    for frame in range(cfg.n_frames):
        yield render_frame(sim, frame)[0]


def scenario_configs(base: SimConfig, kind: str, count: int) -> list[SimConfig]:
    """``count`` scenario configs from ``base``; ``kind`` 'mix' rotates multilane, intersection, parking."""
    kinds = SCENARIOS if kind == "mix" else (kind,)
    if kind != "mix" and kind not in SCENARIOS:
        raise ValueError(f"unknown scenario {kind!r}; choose one of {SCENARIOS} or 'mix'")
    return [dataclasses.replace(base, scenario=kinds[k % len(kinds)], index=k) for k in range(count)]
