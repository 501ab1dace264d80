# coff calibrate: FusionConfig for `coff eval --fusion-config` (only `fusion:` is read)
fusion:
  s_mode: mean_l2
  t1: 0.15
  t2: 0.3
  c1: 1.2
  c2: 1.5
  x_max: 1.0
  y: 2.0
  align: points
  resample: bilinear
  max_senders: 3
  comm_range_m: null
  nms_iou: 0.15
  max_boxes: 100
calibration:
  calibrated:
    t1: 0.15
    t2: 0.3
    c1: 1.2
    c2: 1.5
    x_max: 1.0
    y: 2.0
  paper:
    t1: 0.15
    t2: 0.3
    c1: 1.2
    c2: 1.5
    x_max: 1.8
    y: 2.0
  s_mode: mean_l2
  validate_ap:
    paper: 0.5522045331647889
    calibrated: 0.5947905624860925
  test: {}
  s_observed:
    n: 47
    p10: 1.097448253631592
    p25: 1.3517075777053833
    p50: 1.6827747821807861
    p75: 2.1126428842544556
    p90: 2.666367769241333
  candidates_tried: 27
