# rover-hfr survey settings (rover-hfr RUN --survey config/survey.yaml); every value here is the default.
# Keys and their meaning: docs/hfr.md, "Survey". Unknown keys and bad values are refused, key and file named.
crack_rule:
  join_gap_mm: 25.0        # crack pixels this close are one crack
  min_length_mm: 25.0      # shorter pieces are listed apart, not counted
  min_width_mm: 1.0        # narrower (mean) ones too
  specks_apart: true       # unsure short detections (under 80 mm and 0.6 confidence: mostly texture) are listed apart
  faint_mm: 250.0          # pieces shorter than this and below faint_confidence are listed apart (0 = off)
  faint_confidence: 0.45
orientation_tolerance_deg: 20.0   # longitudinal / transverse within this of travel / across (AASHTO R 85)
severity_mm: [10.0, 75.0]         # ASTM D6433 L&T: L below 10 mm, M 10-75, H above
width_bands_mm: [3.0, 6.0, 10.0]  # sealing bands <3, 3-6, 6-10, >10 mm
section_length_m: null            # null: 10 m, or the whole run when shorter
lane:
  vehicle_offset_m: 0.0           # the vehicle's path, m left of the lane centre (per run: --lane-offset-m)
  bands:                          # right to left, contiguous, m left of the lane centre
  - {zone: right_wheel_path, from_m: -1.2, to_m: -0.45}
  - {zone: between, from_m: -0.45, to_m: 0.45}
  - {zone: left_wheel_path, from_m: 0.45, to_m: 1.2}
  outside_zone: outside
