"""What can go wrong between a sender and the receiver, applied to the data the receiver gets.

Ground truth is never touched: every perturbation changes only what a sender delivers (its pose,
its points, whether its message arrives).  Each is seeded per (seed, scenario, timestamp, cav id),
so the same command gives the same numbers, and one frame's draw does not depend on the others.

* **pose noise** ``(sigma_xy m, sigma_yaw deg)``: Gaussian on each sender's x, y (each axis) and yaw,
  as OpenCOOD and CoAlign add it; **pose bias** ``(xy m, yaw deg)``: a constant offset along the
  world x axis and a constant yaw.
* **delay** ``delay_ms``: the sender's observation from ``round(delay_ms / 100)`` frames earlier
  (10 Hz sequences), with its pose at capture time, while the scene and the GT move on.  A frame
  without that much history has the sender missing.
* **loss** ``drop``: each sender's message lost with that probability.
* **attacks** by one malicious sender (the nearest one, which signs correctly): ``spoof`` pastes the
  points of a real car it sees into empty road in the receiver's range (``spoof_cars`` fakes, whose
  boxes are returned for the attack success rate); ``erase`` removes its points on cars the
  receiver itself cannot see (``erase_cars``); ``replay`` re-sends its cloud of ``replay_ms``
  earlier with the current pose and a fresh timestamp; ``pgd`` perturbs its feature map
  (:mod:`coff.channel.pgd`, applied inside fusion).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from coff.data.types import AgentObservation, CoopFrame
from coff.geometry.boxes import points_in_boxes, world_to_sensor_boxes
from coff.geometry.transforms import invert, pose_to_matrix, transform_points

ATTACKS = ("pgd", "spoof", "erase", "replay")
FRAME_PERIOD_MS = 100.0  # the simulator's and OPV2V's 10 Hz
RECEIVER_BLIND_POINTS = 5  # erase targets: cars the receiver gets fewer of its own points on


@dataclass(frozen=True)
class Perturbation:
    """One setting of the channel; the defaults are a perfect channel."""

    pose_noise: tuple[float, float] = (0.0, 0.0)  # sigma_xy (m, per axis), sigma_yaw (deg)
    pose_bias: tuple[float, float] = (0.0, 0.0)  # xy offset along world x (m), yaw (deg)
    delay_ms: float = 0.0
    drop: float = 0.0
    attack: str | None = None
    spoof_cars: int = 3
    erase_cars: int = 3
    replay_ms: float = 300.0
    pgd_eps: float = 0.5  # L-inf bound of the PGD change, in the feature map's own units
    pgd_steps: int = 10
    seed: int = 0
    # filled while frames are perturbed, for the attack success rates: frame key -> (K, 7) receiver-frame boxes
    fake_boxes: dict = field(default_factory=dict, compare=False, repr=False)
    erased: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        for name in ("pose_noise", "pose_bias"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2 or not all(np.isfinite(value)):
                raise ValueError(f"{name} must be two finite numbers XY_M,YAW_DEG, got {getattr(self, name)}")
            object.__setattr__(self, name, value)
        if min(self.pose_noise) < 0:
            raise ValueError(f"pose_noise sigmas must be >= 0, got {self.pose_noise}")
        if not (self.delay_ms >= 0 and self.replay_ms > 0):
            raise ValueError(f"delay_ms must be >= 0 and replay_ms > 0, got {self.delay_ms}, {self.replay_ms}")
        if not 0 <= self.drop <= 1:
            raise ValueError(f"drop must be a probability in [0, 1], got {self.drop}")
        if self.attack is not None and self.attack not in ATTACKS:
            raise ValueError(f"attack must be one of {', '.join(ATTACKS)}, got {self.attack!r}")
        if self.pgd_eps < 0 or self.pgd_steps < 1 or self.spoof_cars < 1 or self.erase_cars < 1:
            raise ValueError("pgd_eps must be >= 0; pgd_steps, spoof_cars and erase_cars >= 1")

    @property
    def delay_frames(self) -> int:
        return int(round(self.delay_ms / FRAME_PERIOD_MS))

    @property
    def replay_frames(self) -> int:
        return max(1, int(round(self.replay_ms / FRAME_PERIOD_MS)))

    @property
    def history_frames(self) -> int:
        """How many earlier frames a frame needs for this setting to be fully applied."""
        return max(self.delay_frames, self.replay_frames if self.attack == "replay" else 0)

    def targets(self) -> dict:
        """What the attack aimed at, per frame: the spoofed and the erased boxes (receiver frame)."""
        return {"fake_boxes": {k: np.asarray(v).tolist() for k, v in self.fake_boxes.items()},
                "erased_boxes": {k: np.asarray(v).tolist() for k, v in self.erased.items()}}

    def is_clean(self) -> bool:
        return self == Perturbation(seed=self.seed)

    def to_dict(self) -> dict:
        return {"pose_noise": list(self.pose_noise), "pose_bias": list(self.pose_bias), "delay_ms": self.delay_ms,
                "drop": self.drop, "attack": self.attack, "spoof_cars": self.spoof_cars, "erase_cars": self.erase_cars,
                "replay_ms": self.replay_ms, "pgd_eps": self.pgd_eps, "pgd_steps": self.pgd_steps, "seed": self.seed}


def frame_key(frame: CoopFrame) -> str:
    return f"{frame.scenario}/{frame.timestamp}"


def rng_for(seed: int, frame: CoopFrame, cav_id: int, purpose: str) -> np.random.Generator:
    """A generator that depends only on (seed, scenario, timestamp, cav, purpose)."""
    salt = zlib.crc32(f"{frame.scenario}/{frame.timestamp}/{cav_id}/{purpose}".encode())
    return np.random.default_rng([int(seed), salt])


History = Callable[[int], "CoopFrame | None"]  # k -> the same scenario's frame k steps earlier (None: none)


def perturb_frame(frame: CoopFrame, p: Perturbation, history: History | None = None) -> CoopFrame:
    """The frame as the receiver gets it under ``p`` (the receiver itself and the GT unchanged)."""
    if p.is_clean():
        return frame
    senders = []
    for sender in frame.senders:
        delivered = _delivered(frame, sender, p, history)
        if delivered is not None:
            senders.append(delivered)
    attacker = _nearest(frame.receiver, senders)
    if p.attack in ("spoof", "erase", "replay") and attacker is not None:
        senders[attacker] = _attacked(frame, senders[attacker], p, history)
    return replace(frame, agents=[frame.receiver] + senders)


def attacker_index(frame: CoopFrame) -> int | None:
    """Position among ``frame.senders`` of the malicious sender: the nearest (None without senders)."""
    return _nearest(frame.receiver, frame.senders)


def _nearest(receiver: AgentObservation, senders: list[AgentObservation]) -> int | None:
    if not senders:
        return None
    distance = [float(np.hypot(*(s.pose[:2, 3] - receiver.pose[:2, 3]))) for s in senders]
    return int(np.argmin(distance))


def _delivered(frame: CoopFrame, sender: AgentObservation, p: Perturbation,
               history: History | None) -> AgentObservation | None:
    """The sender's message after loss, delay and pose error (None: it never arrives)."""
    if p.drop > 0 and rng_for(p.seed, frame, sender.cav_id, "drop").random() < p.drop:
        return None
    if p.delay_frames:
        earlier = history(p.delay_frames) if history else None
        past = next((a for a in earlier.agents if a.cav_id == sender.cav_id), None) if earlier else None
        if past is None:
            return None  # no observation that old: the message has not arrived
        sender = past
    return _with_pose_error(frame, sender, p)


def _with_pose_error(frame: CoopFrame, sender: AgentObservation, p: Perturbation) -> AgentObservation:
    (sigma_xy, sigma_yaw), (bias_xy, bias_yaw) = p.pose_noise, p.pose_bias
    if sigma_xy == sigma_yaw == bias_xy == bias_yaw == 0:
        return sender
    rng = rng_for(p.seed, frame, sender.cav_id, "pose")
    dx, dy = rng.normal(0.0, sigma_xy, 2) if sigma_xy > 0 else (0.0, 0.0)
    dyaw = rng.normal(0.0, sigma_yaw) if sigma_yaw > 0 else 0.0
    error = pose_to_matrix([dx + bias_xy, dy, 0.0, 0.0, dyaw + bias_yaw, 0.0])
    noisy = sender.pose.copy()
    noisy[:3, :3] = error[:3, :3] @ sender.pose[:3, :3]  # yaw error about the sender's own position
    noisy[:3, 3] = sender.pose[:3, 3] + error[:3, 3]
    return replace(sender, pose=noisy, true_pose=sender.pose if sender.true_pose is None else sender.true_pose)


def _attacked(frame: CoopFrame, sender: AgentObservation, p: Perturbation, history: History | None) -> AgentObservation:
    if p.attack == "replay":
        earlier = history(p.replay_frames) if history else None
        past = next((a for a in earlier.agents if a.cav_id == sender.cav_id), None) if earlier else None
        # an old cloud, re-signed with a fresh timestamp and the current pose: stale content, valid message
        return replace(sender, points=past.points) if past is not None else sender
    if p.attack == "spoof":
        return _spoofed(frame, sender, p)
    return _erased(frame, sender, p)


def _true_pose(agent: AgentObservation) -> np.ndarray:
    return agent.true_pose if agent.true_pose is not None else agent.pose


def _spoofed(frame: CoopFrame, sender: AgentObservation, p: Perturbation) -> AgentObservation:
    """Paste the points of the car the sender sees best at ``spoof_cars`` empty spots of the receiver's range."""
    pose = _true_pose(sender)
    boxes = world_to_sensor_boxes(frame.gt.boxes, pose)
    inside = points_in_boxes(sender.points, boxes, margin=0.1) if len(boxes) else np.zeros((0, len(sender.points)), bool)
    if not len(inside) or inside.sum(axis=1).max() < 20:
        return sender
    source = int(np.argmax(inside.sum(axis=1)))
    car_points, world_box = sender.points[inside[source]], frame.gt.boxes[source]
    receiver_pose = frame.receiver.pose
    rng = rng_for(p.seed, frame, sender.cav_id, "spoof")
    fakes, pasted = [], [sender.points]
    for _ in range(200):  # rejection sampling of empty spots
        if len(fakes) == p.spoof_cars:
            break
        spot = transform_points(np.array([[rng.uniform(8.0, 45.0), rng.uniform(-15.0, 15.0), 0.0]]), receiver_pose)[0]
        taken = np.concatenate([frame.gt.boxes[:, :2], np.array([f[:2] for f in fakes]).reshape(-1, 2)])
        if len(taken) and np.min(np.hypot(*(taken - spot[:2]).T)) < 6.0:
            continue
        shift = np.identity(4)
        shift[:2, 3] = spot[:2] - world_box[:2]
        move = invert(pose) @ shift @ pose  # in the sender's frame: world shift by (spot - car)
        pasted.append(transform_points(car_points, move))
        fakes.append(np.r_[spot[:2], world_box[2:]])
    p.fake_boxes[frame_key(frame)] = world_to_sensor_boxes(np.array(fakes).reshape(-1, 7), receiver_pose)
    return replace(sender, points=np.concatenate(pasted).astype(np.float32))


def _erased(frame: CoopFrame, sender: AgentObservation, p: Perturbation) -> AgentObservation:
    """Remove the sender's points on up to ``erase_cars`` cars the receiver itself hardly sees."""
    boxes = world_to_sensor_boxes(frame.gt.boxes, _true_pose(sender))
    if not len(boxes):
        return sender
    inside = points_in_boxes(sender.points, boxes, margin=0.3)
    own = frame.gt.visibility.get(frame.receiver.cav_id)
    blind = np.ones(len(boxes), bool) if own is None else np.asarray(own) < RECEIVER_BLIND_POINTS
    candidates = np.flatnonzero(blind & (inside.sum(axis=1) >= 10) & (frame.gt.ids != sender.cav_id))
    order = candidates[np.argsort(-inside.sum(axis=1)[candidates], kind="stable")][:p.erase_cars]
    p.erased[frame_key(frame)] = world_to_sensor_boxes(frame.gt.boxes[order], frame.receiver.pose)
    keep = ~inside[order].any(axis=0)
    return replace(sender, points=sender.points[keep])


def perturbed_frames(dataset, p: Perturbation, skip_first: int = 0):
    """Every frame of ``dataset`` as the receiver gets it under ``p``, scenario by scenario in time order.

    The first ``skip_first`` frames of each scenario are left out, so that settings needing history
    (delay, replay) are compared on the same frames as the clean channel.
    """
    for scenario in dataset.scenarios():
        stamps = dataset.timestamps(scenario)
        for i in range(skip_first, len(stamps)):
            def history(k: int, i: int = i, scenario: str = scenario):
                return dataset.frame(scenario, stamps[i - k]) if i - k >= 0 else None
            yield perturb_frame(dataset.frame(scenario, stamps[i]), p, history)


def count_frames(dataset, skip_first: int = 0) -> int:
    return sum(max(0, len(dataset.timestamps(s)) - skip_first) for s in dataset.scenarios())
