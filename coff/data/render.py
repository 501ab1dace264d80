"""Bird's-eye-view drawings of cooperative frames (matplotlib, Agg; no pyplot global state).

The primitives (``draw_points``, ``draw_boxes``, ``draw_agents``, ``draw_range_ring``) take an
``Axes`` and arrays already in the frame to draw in (the receiver's, usually), so the evaluation
report can reuse them to draw predictions against GT.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from coff.data.types import CoopFrame
from coff.geometry.boxes import bev_corners, points_in_boxes
from coff.geometry.conventions import NEAR_FAR_SPLIT_M
from coff.geometry.transforms import sender_to_receiver, transform_points, yaw_of

AGENT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink",
                 "tab:olive", "tab:cyan", "tab:red", "tab:gray")


def agent_colour(k: int) -> str:
    """The colour of the k-th agent of a frame (receiver = 0)."""
    return AGENT_COLOURS[k % len(AGENT_COLOURS)]


def draw_points(ax: Axes, points: np.ndarray, colour: str, label: str | None = None,
                size: float = 0.5, max_points: int = 200_000, seed: int = 0) -> None:
    """Scatter the x, y of ``(N, >=2)`` points; subsampled to ``max_points`` to keep files small."""
    if len(points) > max_points:
        points = points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]
    # A legend marker as large as the dots would be invisible, hence the separate proxy size.
    ax.scatter(points[:, 0], points[:, 1], s=size, c=colour, linewidths=0, rasterized=True)
    if label is not None:
        ax.scatter([], [], s=20, c=colour, label=label)


def draw_boxes(ax: Axes, boxes: np.ndarray, values: np.ndarray | None = None, cmap: str = "viridis",
               norm: Normalize | None = None, edgecolour: str = "black", linestyle: str = "-",
               linewidth: float = 1.0, label: str | None = None, alpha: float = 0.6) -> ScalarMappable | None:
    """Draw (N, 7) boxes as BEV footprints with a heading tick.

    With ``values`` the faces are shaded by ``cmap(norm(values))`` and the mappable for a colorbar
    is returned; without, only outlines are drawn (predictions over GT, for instance).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    mappable = None
    if values is not None:
        values = np.asarray(values, dtype=np.float64)
        norm = norm or Normalize(vmin=0.0, vmax=max(float(values.max(initial=0.0)), 1.0))
        mappable = ScalarMappable(norm=norm, cmap=colormaps[cmap])
    corners = bev_corners(boxes) if len(boxes) else np.zeros((0, 4, 2))
    # One collection per kind, not a patch per box: a 360-degree frame has hundreds of boxes per panel
    faces = mappable.to_rgba(values) if mappable is not None else "none"
    ax.add_collection(PolyCollection(corners, closed=True, facecolors=faces, edgecolors=edgecolour,
                                     alpha=alpha if mappable is not None else 1.0, linestyles=linestyle,
                                     linewidths=linewidth, label=label if len(corners) else None))
    fronts = corners[:, [0, 3]].mean(axis=1)  # corners 0 and 3 are the front (+l/2) edge
    ax.add_collection(LineCollection(np.stack([boxes[:, :2], fronts], axis=1), colors=edgecolour,
                                     linewidths=linewidth))
    return mappable


def draw_agents(ax: Axes, poses: Sequence[np.ndarray], colours: Sequence[str],
                labels: Sequence[str] | None = None, arrow_length: float = 5.0) -> None:
    """Mark each agent's position with a dot and its heading with an arrow (poses in the drawing frame)."""
    for k, (pose, colour) in enumerate(zip(poses, colours)):
        x, y, yaw = pose[0, 3], pose[1, 3], yaw_of(pose)
        ax.plot(x, y, marker="o", markersize=7, color=colour, markeredgecolor="black")
        ax.annotate("", xy=(x + arrow_length * np.cos(yaw), y + arrow_length * np.sin(yaw)), xytext=(x, y),
                    arrowprops={"arrowstyle": "-|>", "color": colour, "linewidth": 2})
        if labels is not None:
            ax.annotate(labels[k], (x, y), xytext=(4, 4), textcoords="offset points", fontsize=8)


def draw_range_ring(ax: Axes, radius: float = NEAR_FAR_SPLIT_M, centre=(0.0, 0.0)) -> None:
    """Dashed circle of ``radius`` metres (the paper's near/far boundary by default)."""
    ax.add_patch(Circle(centre, radius, fill=False, linestyle="--", edgecolor="dimgray", linewidth=1.0,
                        label=f"{radius:g} m"))


def points_on_objects(frame: CoopFrame) -> np.ndarray:
    """(N,) points received on each GT object, summed over agents (counted from points if unrecorded)."""
    if frame.gt.visibility:
        return frame.gt.points_total()
    counts = np.zeros(len(frame.gt.ids), dtype=np.int64)
    for agent in frame.agents:
        counts += points_in_boxes(agent.points, frame.gt.in_sensor_frame(agent.pose)).sum(axis=1)
    return counts


def render_frame(frame: CoopFrame, out: str | Path, view_range_m: float | None = None, dpi: int = 120) -> Path:
    """Write a BEV PNG of ``frame`` in the receiver frame: points per agent, shaded GT, agents, 20 m ring."""
    fig = Figure(figsize=(9, 8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    receiver_pose = frame.receiver.pose
    agent_poses = [sender_to_receiver(a.pose, receiver_pose) for a in frame.agents]
    colours = [agent_colour(k) for k in range(len(frame.agents))]
    names = [f"{'receiver' if k == 0 else 'sender'} {a.cav_id} ({len(a.points)} pts)"
             for k, a in enumerate(frame.agents)]
    for agent, pose, colour, name in zip(frame.agents, agent_poses, colours, names):
        draw_points(ax, transform_points(agent.points, pose), colour, label=name)
    gt_boxes = frame.gt_in_receiver_frame()
    mappable = draw_boxes(ax, gt_boxes, values=points_on_objects(frame), label="ground truth")
    if mappable is not None:
        fig.colorbar(mappable, ax=ax, shrink=0.85, label="LiDAR points on object (all agents)")
    draw_agents(ax, agent_poses, colours, labels=[str(a.cav_id) for a in frame.agents])
    draw_range_ring(ax)
    half = view_range_m or _auto_range(gt_boxes, agent_poses)
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, receiver frame: forward)")
    ax.set_ylabel("y (m, receiver frame: left)")
    ax.set_title(f"{frame.scenario} / {frame.timestamp}: {len(frame.agents)} agents, {len(gt_boxes)} objects")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="upper right", fontsize=7, markerscale=1.0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    return out


def _auto_range(boxes: np.ndarray, poses: Sequence[np.ndarray]) -> float:
    """Half-width that shows every object and agent with a margin (25 m to 120 m)."""
    xy = np.concatenate([boxes[:, :2].reshape(-1, 2), np.array([p[:2, 3] for p in poses]).reshape(-1, 2)])
    reach = float(np.abs(xy).max(initial=0.0)) + 10.0
    return float(np.clip(reach, 25.0, 120.0))
