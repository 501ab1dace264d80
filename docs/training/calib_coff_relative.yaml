# coff calibrate: FusionConfig for `coff eval --fusion-config` (only `fusion:` is read)
fusion:
  s_mode: relative
  t1: 0.15
  t2: 0.4851
  c1: 1.2
  c2: 1.2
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
    t1: 0.15
    t2: 0.4851
    c1: 1.2
    c2: 1.2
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
    paper: 0.5668696040571297
    calibrated: 0.5707115555464068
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
        precision: 0.993103448275862
        recall: 0.5977130977130977
        ap: 0.8863410641471808
        tp: 576
        fp: 4
        gt: 962
      far:
        precision: 0.9807692307692307
        recall: 0.247574862927035
        ap: 0.509774732858544
        tp: 1173
        fp: 23
        gt: 4742
      all:
        precision: 0.9847972972972973
        recall: 0.30662692847124823
        ap: 0.5753887152754367
        tp: 1749
        fp: 27
        gt: 5704
  s_observed:
    n: 211
    p10: 0.27144476771354675
    p25: 0.35159099102020264
    p50: 0.48505279421806335
    p75: 0.588773787021637
    p90: 0.68434077501297
  decision:
    paper:
      branches:
      - 0.0
      - 0.14691943127962084
      - 0.8530805687203792
      x_p10: 1.8
      x_p90: 1.8004354434470606
      x_spread: 0.00043544344706059057
      holds: false
    calibrated:
      branches:
      - 0.0
      - 0.5023696682464455
      - 0.4976303317535545
      x_p10: 1.5
      x_p90: 2.2371949523687364
      x_spread: 0.7371949523687364
      holds: true
    asked:
      max_branch_share: 0.7
      min_x_spread: 0.2
  candidates_tried: 43
