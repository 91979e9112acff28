# HFR parameters calibrated by tools/calibrate_hfr.py on the training split only.
# date: 2026-12-25T12:20:28Z
# data: every dataset of the split
# split: models/split.json
# training_images: {'cfd': 72, 'deepcrack': 239}
# seeds: yolo
# model: work-tmp/s16/cand150/crack-yolov8n-seg.onnx
# grid_k1: 0.05
# grid_k2: 0.10,0.16,0.25
# grid_max_entropy_bits: 20.0
# grid_seed_min_area_px: 0
# grid_ridge_min: 16.0
# grid_protect_min: 0.8,0.9
# grid_grow_steps: 40
# grid_snap: 0.1,0.3,0.5
# grid_snap_wide: 2,3
# grid_snap_band: 2
# objective: mean of exact F1 and 2-px F1, pooled per dataset, averaged over datasets, less 0.5 x |width error| per dataset
# train_objective: 0.7462
# train_f1: 0.7015
# train_iou: 0.5415
# train_f1_tol2: 0.8657
# train_width_error_cfd: -0.0022
# train_width_error_deepcrack: -0.1474
# seconds: 873.0
smooth_sigma_px: 0.7
polarity: auto
bright_margin: 8.0
seeds:
  min_confidence: 0.3
  min_area_px: 0
  support_px: 0
windows:
  size_px: 33
  stride_px: 16
  search_px: 4
  dark_quantile: 0.25
  min_sigma: 4.0
membership:
  tensor_sigma_px: 2.0
  line_px: 7
  orientations: 8
  range_split: 0.5
  cv_window_px: 7
  cv_ref: 0.25
  ridge_sigma_px: 1.5
morphology:
  k1: 0.05
  k2: 0.25
  grow_steps: 40
  growth: ridge
  ridge_min: 16.0
  prior_min: 0.5
  protect_min: 0.8
  min_area_px: 10
  max_entropy_bits: 20.0
  k2_step: 0.05
  k2_max: 0.9
watershed:
  levels: 12
boundary:
  band_px: 2
  psi_min: 0.1
  min_half_width_px: 3.0
