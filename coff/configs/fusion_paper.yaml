# The paper's CoFF, literally: S as the paper's text reads it (mean over the overlap of the L2
# distance between the two feature vectors) and the paper's constants, tuned on its own network.
# On coff's networks this S is far above t2 for every sender, so X = 1.8 for all (docs/fusion.md).
# usage: coff eval --fusion-config coff/configs/fusion_paper.yaml
fusion:
  s_mode: mean_l2
  t1: 0.15
  t2: 0.3
  c1: 1.2
  c2: 1.5
  x_max: 1.8
  y: 2.0
