"""Domain randomisation: one style per scene, within the documented ranges, from its own stream."""
import dataclasses

import numpy as np

from coff.sim.lidar import LidarModel
from coff.sim.materials import REFLECTIVITY
from coff.sim.simulate import SimConfig, prepare
from coff.sim.style import sample_style


def test_styles_vary_within_their_ranges_and_repeat_with_the_seed():
    styles = [sample_style(np.random.default_rng(k), 64) for k in range(40)]
    for name, lo, hi in (("camber", 0.01, 0.03), ("kerb_height", 0.10, 0.18), ("grade", -0.02, 0.02),
                         ("clutter", 0.5, 1.5), ("detect_range_scale", 0.8, 1.2), ("dropout", 0.005, 0.04)):
        values = np.array([getattr(s, name) for s in styles])
        assert values.min() >= lo and values.max() <= hi, name
        assert values.std() > 0.2 * (hi - lo) / np.sqrt(12), name  # really spread, not one value
    gains = np.array([s.reflectivity / REFLECTIVITY for s in styles])
    assert 0.15 < np.log(gains).std() < 0.35  # log-normal sigma 0.25 (clipping aside)
    a, b = sample_style(np.random.default_rng(3), 64), sample_style(np.random.default_rng(3), 64)
    assert a.to_dict() == b.to_dict() and len(a.elevation_offsets_deg) == 64


def test_style_makes_the_scenes_sensor_unit_and_clean_leaves_it_plain():
    model = LidarModel.load("hdl64")
    style = sample_style(np.random.default_rng(1), model.n_beams)
    unit = style.lidar(model)
    assert unit.detect_range == model.detect_range * style.detect_range_scale
    assert unit.range_noise == model.range_noise * style.range_noise_scale and unit.dropout == style.dropout
    clean = sample_style(np.random.default_rng(1), model.n_beams, realistic=False).lidar(model)
    assert clean.sweep_sectors == 1 and clean.beam_divergence_mrad == 0 and clean.detect_range > 1e5


def test_the_style_stream_changes_the_world_not_the_layout():
    cfg = SimConfig(scenario="intersection", n_senders=1, n_frames=1, seed=6)
    a, b = prepare(cfg), prepare(dataclasses.replace(cfg, index=0))
    assert a.style.to_dict() == b.style.to_dict()
    other = prepare(dataclasses.replace(cfg, seed=7))
    assert other.style.to_dict() != a.style.to_dict()
    # An explicit --dropout wins over the style's draw.
    forced = prepare(dataclasses.replace(cfg, dropout=0.0))
    assert forced.grid.lidar.dropout == 0.0 and a.grid.lidar.dropout == a.style.dropout
