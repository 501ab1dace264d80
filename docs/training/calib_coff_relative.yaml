# coff calibrate: FusionConfig for `coff eval --fusion-config` (only `fusion:` is read)
fusion:
  s_mode: relative
  t1: 0.346
  t2: 0.346
  c1: 1.2
  c2: 1.5
  x_max: 1.5
  y: 2.5
  x_scope: sender
  x_window: 9
  align: features
  resample: bilinear
  max_senders: 3
  comm_range_m: null
  nms_iou: 0.15
  max_boxes: 100
calibration:
  calibrated:
    t1: 0.346
    t2: 0.346
    c1: 1.2
    c2: 1.5
    x_max: 1.5
    y: 2.5
  paper:
    t1: 0.15
    t2: 0.3
    c1: 1.2
    c2: 1.5
    x_max: 1.8
    y: 2.0
  s_mode: relative
  validate_ap:
    paper: 0.5729318676112083
    calibrated: 0.5766546399896376
  test:
    ego:
      near:
        precision: 1.0
        recall: 0.2817047817047817
        ap: 0.8238106769989609
        tp: 271
        fp: 0
        gt: 962
      far:
        precision: 1.0
        recall: 0.025727541121889498
        ap: 0.1383653125435587
        tp: 122
        fp: 0
        gt: 4742
      all:
        precision: 1.0
        recall: 0.06889901823281908
        ap: 0.2610923604803087
        tp: 393
        fp: 0
        gt: 5704
    fcooper:
      near:
        precision: 1.0
        recall: 0.29521829521829523
        ap: 0.8412038807662205
        tp: 285
        fp: 0
        gt: 962
      far:
        precision: 1.0
        recall: 0.079291438211725
        ap: 0.3454396195693356
        tp: 375
        fp: 0
        gt: 4742
      all:
        precision: 1.0
        recall: 0.11570827489481066
        ap: 0.4340938546349338
        tp: 660
        fp: 0
        gt: 5704
    paper:
      near:
        precision: 0.9963369963369964
        recall: 0.5634095634095634
        ap: 0.8786160651585334
        tp: 544
        fp: 2
        gt: 962
      far:
        precision: 0.9836363636363636
        recall: 0.22859552931252636
        ap: 0.5034690538348388
        tp: 1082
        fp: 18
        gt: 4742
      all:
        precision: 0.9878493317132442
        recall: 0.2850631136044881
        ap: 0.5687394342970045
        tp: 1626
        fp: 20
        gt: 5704
    calibrated:
      near:
        precision: 0.9948805460750854
        recall: 0.603950103950104
        ap: 0.8871209134230895
        tp: 583
        fp: 3
        gt: 962
      far:
        precision: 0.9836488812392427
        recall: 0.24145929987347112
        ap: 0.5104552353706252
        tp: 1143
        fp: 19
        gt: 4742
      all:
        precision: 0.9874141876430206
        recall: 0.3025946704067321
        ap: 0.5760677190224994
        tp: 1726
        fp: 22
        gt: 5704
  s_observed:
    n: 70
    p10: 0.2630127102136612
    p25: 0.34600306302309036
    p50: 0.44432732462882996
    p75: 0.5878694951534271
    p90: 0.725604647397995
  candidates_tried: 52
