"""Byte counts of every payload, checked by hand."""
import numpy as np
import torch

from coff.eval import bandwidth


def test_raw_points_are_four_float32_per_point():
    assert bandwidth.raw_points_bytes(1000) == 1000 * 4 * 4
    assert bandwidth.raw_points_bytes(0) == 0


def test_dense_map_bytes_at_the_default_grid():
    # (128, 100, 88) fp32 = 1,126,400 values * 4 bytes
    assert bandwidth.dense_map_bytes((128, 100, 88)) == 4_505_600
    assert bandwidth.dense_map_bytes((128, 100, 88), bandwidth.FLOAT16_BYTES) == 2_252_800


def test_sparse_map_counts_cells_not_elements():
    m = torch.zeros(128, 100, 88)
    m[0, 3, 4] = 1.0  # one channel set: still one whole cell on the wire
    m[:, 10, 20] = 2.0
    m[5, 99, 87] = 0.5
    assert bandwidth.nonzero_cells(m) == 3
    assert bandwidth.nonzero_cells(m.numpy()) == 3
    # 8,800 cells: a 1,100-byte bitmap, then 3 cells of 128 fp16 values
    assert bandwidth.sparse_map_bytes(3, (128, 100, 88)) == 1100 + 3 * 256
    assert bandwidth.sparse_map_bytes(3, (128, 100, 88), bandwidth.FLOAT32_BYTES) == 1100 + 3 * 512
    # a 360-degree grid of 352 x 200 = 70,400 cells; an odd count rounds up to whole bytes
    assert bandwidth.cell_bitmap_bytes(352 * 200) == 8800 and bandwidth.cell_bitmap_bytes(9) == 2
    assert bandwidth.sparse_map_bytes(1, (128, 200, 352)) == 8800 + 256


def test_map_payloads_agree_with_the_formulas():
    rng = np.random.default_rng(0)
    m = torch.zeros(16, 8, 8)
    cells = rng.choice(64, 10, replace=False)
    m.view(16, -1)[:, torch.from_numpy(cells)] = 1.0
    sizes = bandwidth.map_payloads(m)
    assert sizes["dense32"] == 16 * 64 * 4
    assert sizes["dense16"] == 16 * 64 * 2
    assert sizes["sparse16"] == 8 + 10 * 32  # an 8-byte bitmap of 64 cells
    assert sizes["sparse32"] == 8 + 10 * 64


def test_boxes_and_link_budget():
    assert bandwidth.boxes_bytes(5) == 5 * 8 * 4
    assert bandwidth.LINK_BUDGET_BYTES == 337_500  # 27 Mbit/s / 10 Hz / 8
    assert bandwidth.fits_link(337_500) and not bandwidth.fits_link(337_501)
    assert not bandwidth.fits_link(float("nan"))
    # the dense fp32 map of the paper's grid does not fit; Cooper's raw HDL-64 cloud does not either
    assert not bandwidth.fits_link(bandwidth.dense_map_bytes((128, 100, 88)))
    assert not bandwidth.fits_link(bandwidth.raw_points_bytes(120_000))
    assert abs(bandwidth.megabits(337_500) - 2.7) < 1e-12


def test_wire_size_of_a_real_message():
    pytest = __import__("pytest")
    message = pytest.importorskip("coff.v2v.message")
    from coff.geometry.grid import BEVGrid

    grid = BEVGrid()
    rng = np.random.default_rng(1)
    m = torch.zeros(128, *grid.map_shape)
    cells = torch.from_numpy(rng.choice(m.shape[1] * m.shape[2], 50, replace=False))
    m.view(128, -1)[:, cells] = torch.from_numpy(rng.uniform(0.1, 5.0, (128, 50)).astype(np.float32))
    unsigned = len(message.encode_message(m, sender=1, seq=0, gen_ns=0, scenario="eval", frame="000000",
                                          pose=np.zeros(6), grid=grid, model="eval"))
    wire = bandwidth.wire_bytes(m, grid)
    # the header records the encoding time (encode_us), so its length varies by a few digits
    assert abs(wire - (unsigned + bandwidth.SIGNATURE_BYTES)) <= 8
    # random fp16 values barely compress: at least the values, at most sparse16 plus a 4 KiB header
    assert 50 * 128 * 2 * 0.8 < wire < bandwidth.sparse_map_bytes(50, tuple(m.shape)) + 4096 + 100
    assert abs(bandwidth.map_payloads(m, grid)["wire"] - wire) <= 8
