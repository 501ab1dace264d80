"""Warping sender maps into the receiver grid and fusing them (ego, late, early, F-Cooper, CoFF).

Entry points: :mod:`coff.fusion.pipeline` (fuse_maps, fuse_frame, detect_frame), the strategies in
ego.py / maxout.py / coff.py / late.py / early.py, :mod:`coff.fusion.warp` and
:class:`coff.fusion.config.FusionConfig`.  The maths is in docs/fusion.md.
"""
