"""The data an evaluation reads besides the frames: each scenario's LiDAR name, and the demo set."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

from tqdm import tqdm

from coff.data.opv2v import read_protocol
from coff.data.types import CoopFrame

# The paper's three rows; each row gets scenarios with 1, 2 and 3 senders.
DEMO_ROWS = (("multilane", "hdl64"), ("intersection", "vlp16"), ("parking", "vlp16"))


def read_lidars(root: Path, split: str, scenarios: Iterable[str]) -> dict[str, str]:
    """Scenario -> LiDAR model name from each data_protocol.yaml (empty when not recorded)."""
    out = {}
    for scenario in scenarios:
        found = _find_key(read_protocol(root, split, scenario), "lidar")
        out[scenario] = found.get("name", "") if isinstance(found, dict) else str(found or "")
    return out


def _find_key(doc, key: str):
    if isinstance(doc, dict):
        if key in doc:
            return doc[key]
        for value in doc.values():
            found = _find_key(value, key)
            if found is not None:
                return found
    return None


def dataset_frames(dataset) -> Iterable[CoopFrame]:
    """Every frame of an OPV2VDataset in order."""
    for i in range(len(dataset)):
        yield dataset[i]


def make_demo_data(root: Path, split: str = "test", seed: int = 2021, scenarios_per_row: int = 3,
                   frames: int = 3, progress: bool = True) -> list[str]:
    """Simulate the demo set (fixed seed) into an OPV2V folder; scenarios already there are kept."""
    from coff.data.opv2v import write_frame, write_protocol
    from coff.sim.simulate import SimConfig, simulate_scenario

    configs = [SimConfig(scenario=kind, lidar=lidar, n_senders=1 + k % 3, n_frames=frames, seed=seed, index=k,
                         split=split) for kind, lidar in DEMO_ROWS for k in range(scenarios_per_row)]
    names = []
    bar = tqdm(total=len(configs) * frames, desc="simulate demo set", disable=not progress, unit="frame")
    for sim in configs:
        names.append(sim.name)
        if read_protocol(root, split, sim.name).get("config") == sim.settings()["config"] \
                and any((Path(root) / split / sim.name).glob("coff_gt_*.yaml")):  # older coff wrote no GT file
            bar.update(frames)  # same settings already on disk: the seed makes it the same data
            continue
        for frame in simulate_scenario(sim):
            write_frame(root, split, frame)
            bar.update(1)
        write_protocol(root, split, sim.name, sim.settings())
    bar.close()
    return names
