# The rover's configuration: every key, its default and what it means.
# Loaded by `rover run --config FILE` into validated dataclasses (core/config.py):
# an unknown key, a wrong type or an out-of-range value stops the daemon with the
# key and this file named. Any key can be overridden on the command line, e.g.
# `rover run --config config/rover.yaml --run.speed-mps 0.4`.
# Generated from the schema by `python -m rover.config_doc`; edit values freely.

vehicle:
  id: rover01  # vehicle identifier, used in bundle names and uploads

camera:
  backend: sim  # camera driver (one of sim, picamera2, replay)
  width: 800  # frame width, px (range [64, 4056])
  height: 600  # frame height, px (range [48, 3040])
  fps: 10.0  # capture rate, frames per second (range [0.5, 120.0])
  exposure_us: 2000  # fixed exposure time, microseconds (range [10, 200000])
  analogue_gain: 2.0  # fixed analogue gain (range [1.0, 16.0])
  calibration: null  # camera.yaml with K, dist, tilt_deg, height_m (picamera2)
  replay_bundle: null  # bundle to play back (replay backend)
  replay_realtime: true  # replay at the recorded frame times
  stall_timeout_s: 2.0  # no frame within this time = camera stall (range [0.1, 60.0])
  sensor_size: [0, 0]  # picamera2: sensor mode to pin, px (e.g. 1640 1232 on an IMX219); 0 0 = not pinned, refused by the picamera2 driver
  scaler_crop: [0, 0, 0, 0]  # picamera2: the ScalerCrop (x y w h, sensor px) the calibration was made with; all 0 = not checked
  colour_gains: [0.0, 0.0]  # picamera2: fixed red, blue colour gains; 0 0 = let AWB settle at start, then lock it
  jpeg_quality: 92  # JPEG quality of stored frames (range [50, 100])

motor:
  backend: sim  # 'serial' = a real controller on `port`; 'sim' = simulated controller on a pty (one of serial, sim)
  port: /dev/ttyAMA0  # serial device of the motor controller
  baud: 115200  # serial baud rate (range [1200, 3000000])
  failsafe_timeout_s: 0.3  # controller stops motors when no valid packet arrives in this time (range [0.05, 5.0])
  ack_timeout_s: 0.1  # wait for an acknowledgement (range [0.01, 2.0])
  retries: 3  # retransmissions before the link counts as lost (range [0, 20])
  heartbeat_hz: 10.0  # heartbeat / odometry polling rate (range [1.0, 100.0])
  reconnect_s: 10.0  # a lost link is retried with back-off this long (motors stopped by the controller failsafe meanwhile) before the run faults; 0 = fault at once (range [0.0, 600.0])
  main_loop_stale_s: 5.0  # heartbeats are withheld (so the controller failsafe stops the motors) once the main loop is silent this long; raised to 2 x camera.stall_timeout_s + 1 where that is longer (range [0.5, 120.0])

operator:
  button:
    backend: mock  # 'gpio' = gpiozero on a real pin; 'mock' = gpiozero MockFactory (one of gpio, mock, none)
    pin: 17  # BCM pin of the start/stop button (range [0, 40])
    hold_s: 3.0  # hold this long = stop now (range [0.5, 30.0])
    bounce_s: 0.05  # debounce time (range [0.0, 1.0])
  console:
    backend: sim  # 'serial' = `port`; 'sim' = a pty whose path is logged (one of serial, sim, none)
    port: /dev/ttyGS0  # serial device of the operator console
    baud: 115200  # baud (range [1200, 3000000])

pose:
  imu: none  # heading source; 'none' = the fixed heading, 'bno055' = a Bosch BNO055 on I2C, 'bno08x' = a BNO080/085/086 on I2C (one of none, sim, bno055, bno08x)
  imu_i2c_address: 40  # I2C address of the IMU: BNO055 0x28 (0x29 with ADR high); BNO08x 0x4a (0x4b), where the default 0x28 means 0x4a (range [8, 119])
  fixed_heading_rad: 0.0  # heading when no IMU is configured (range [-3.1416, 3.1416])
  sim_imu_bias_drift_rad_per_s: 0.0002  # simulated IMU: gyro bias (heading drift rate) (range [0.0, 0.1])
  sim_imu_noise_rad: 0.001  # simulated IMU: white heading noise (range [0.0, 0.5])

run:
  speed_mps: 0.5  # fixed driving speed (range [0.05, 3.0])
  distance_m: 0.0  # stop after this odometry distance; 0 = until stopped (range [0.0, 100000.0])
  out_dir: runs  # folder that receives one bundle per run
  min_free_mb: 200.0  # stop the run when free space falls below this (range [0.0, 1000000.0])
  max_run_mb: 0.0  # stop the run when the bundle exceeds this size; 0 = no limit (range [0.0, 10000000.0])
  vision_queue: 8  # frames waiting for vision before new ones are dropped (range [1, 1000])
  autostart: false  # start a run as soon as the hardware is up

vision:
  enabled: true  # run on-board vision (stitching, detection)
  stitch:
    enabled: true  # build the strip map during the run
    mm_per_px: 1.0  # ground resolution of the bird's-eye view and strip (range [0.1, 10.0])
    footprint_far_m: 0.55  # bird's-eye view reaches this far ahead of the camera, m (range [0.1, 5.0])
    half_width_m: 0.4  # bird's-eye view half width (cropped further to what the frame sees), m (range [0.05, 3.0])
    paint_near_m: 0.1  # frames paint the strip from this ground distance ahead... (range [0.0, 5.0])
    paint_far_m: 0.4  # ...to this one (best-resolved part of the footprint), m (range [0.05, 5.0])
    enhance_sigma_px: 0.8  # Gaussian smoothing of each frame, px (range [0.0, 5.0])
    enhance_sharpen: 0.5  # weight of the Laplacian sharpening term (range [0.0, 5.0])
    register_scale: 0.4  # SIFT runs on the bird's-eye view resized by this factor (range [0.1, 1.0])
    sift_features: 500  # SIFT keypoints per frame (range [50, 5000])
    keyframe_m: 0.3  # frames register to a keyframe until it lies this far behind (fewer links in the chain = less drift) (range [0.0, 2.0])
    min_inliers: 20  # fewer RANSAC inliers = rejected registration, odometry used (range [6, 1000])
    max_disagreement_mm: 25.0  # registration further than this from the odometry prediction is rejected (range [1.0, 500.0])
    blend_sigma_px: 6.0  # width of the Gaussian alpha ramp at the stitching frontier (range [0.5, 100.0])
    pyramid_levels: 0  # Laplacian-pyramid blending of the overlap; 0 = alpha only (range [0, 6])
    ba_every: 5  # windowed bundle adjustment every N frames; 0 = off (range [0, 1000])
    ba_window: 10  # frames in the bundle-adjustment window (range [3, 100])
    ba_window_keyframes: 0  # the adjustment window also reaches back to hold this many keyframes (up to 60 frames): at 0.2 m/s a keyframe is 15-17 frames back, and a window of ba_window frames then never holds a keyframe link (a window starts after any frame whose link leaves it). Rule BW on two fresh roads: jumps within 5 mm on 16 -> 20 of 24 rows, but rows within 2 cm 20 -> 19, so off (bench/RESULTS.md, Stitching, session 17); 0 = ba_window frames only (range [0, 10])
    ba_smoothness: 0.05  # weight of the smoothness term on consecutive motions (range [0.0, 100.0])
    odometry_scale_sigma: 0.015  # relative scale uncertainty of odometry (range [0.0001, 1.0])
    bev_scale_sigma: 0.003  # relative scale uncertainty of the calibrated bird's-eye view (range [0.0001, 1.0])
    tile_px: 1024  # strip tile size, px (range [64, 8192])
    cache_tiles: 8  # strip tiles held in memory (range [2, 256])
    stretch_px: 1024  # finished strip handed to the detector in stretches of this many columns (range [64, 100000])
    flush_every: 50  # write tiles, strip.json and trajectory.csv every N frames (range [1, 100000])
    mount_solve: true  # solve each frame's mount pitch and height (vision/mount.py) while the gate mount_min_frames_per_keyframe holds: single-frame jumps of the camera track from vibration 7.4 -> 3.0 mm (median of 16 simulated roads; the default since session 11, bench/RESULTS.md, Stitching)
    mount_mean_hold: 10.0  # with mount_solve: the window's mean pitch and height are held at the calibration this many times as stiffly as its frames' own priors hold it (left free, the common offset drifted 0.9 mrad / 0.9 mm and the chain came out 0.2 % short: bench/RESULTS.md, Stitching, session 11); 0 = off (range [0.0, 10000.0])
    cross_links: 2  # a new keyframe is also registered to this many of the frames between it and the old keyframe (a second measure of the rotation between keyframes, the chain's weakest link): the default since session 14, by rule X on two fresh roads, largest error summed over 24 rows 455.2 -> 407.9 mm (bench/RESULTS.md, Stitching, session 14); 0 = off (range [0, 10])
    cross_links_tracked: true  # with cross_links: each cross link is tracked too (keyframe_link_track_px, corners followed by patch alignment from the keypoint match), so it measures the rotation between the keyframes as finely as the keyframe link does; the frames between keep their BEV while in the window. The default since session 17, by rule XT on two fresh roads: largest error summed over 24 rows 452.2 -> 355.5 mm, rows within 2 cm 16 -> 18, CPU -2.6 % (bench/RESULTS.md, Stitching, session 17); false = keypoint cross links, as before
    chain_min_frames_per_keyframe: 3.0  # fine_keyframe_link applies only while the measured motion leaves at least this many frames per keyframe (below 3 it cost more than it gained: bench/RESULTS.md, Stitching, session 9); 0 = always (range [0.0, 100.0])
    mount_min_frames_per_keyframe: 0.0  # mount_solve applies only while the measured motion leaves at least this many frames per keyframe; 0 = always (the default since session 14, with keyframe_link_track_ungated: at 4 fps and at 1 m/s the largest error 211.7 -> 65.3 mm over 4 fresh held-out rows, 369 -> 160 mm over 8 before, under 50 ms a frame: bench/RESULTS.md, Stitching, session 14) (range [0.0, 100.0])
    dense_link_mount: false  # with mount_solve: a frame linked by the dense matcher (weak texture) has its mount solved too, from the keystone of a homography alignment (vision/weak_texture.py): its single-frame jumps go, but where dense frames are many the chain lost 10-25 mm on held-out roads (bench/RESULTS.md, Stitching, session 13)
    fine_keyframe_link: true  # register each new keyframe to the old one again on finer keypoints: half the rotation noise per link (0.13 against 0.28 mrad), the chain's lateral drift with it (bench/RESULTS.md, Stitching, session 9); one more SIFT pass per keyframe
    keyframe_link_track_px: 25  # the keyframe link tracked: corners of the new keyframe followed into the old one by patch alignment (Lucas-Kanade, this window in px), seeded by the fine link, with the link's own keystone fitted (or with mount_solve, the frame's mount): half the fine link's rotation noise (0.06 against 0.14 mrad); 0 = off (range [0, 99])
    keyframe_link_track_ungated: true  # below the fine link's gate (chain_min_frames_per_keyframe) the keyframe link is still tracked (keyframe_link_track_px), seeded by the keyframe match instead of the fine link: the tracked link's heading at low frame rates without the fine pass's cost (the default since session 14; false = untracked there, as before)
    dense_keyframe_track: false  # a dense-linked frame that becomes the keyframe (weak texture) has its link tracked too (keyframe_link_track_px), seeded by the dense match, and its mount fitted on the tracked pairs: on held-out roads from 69.5 to 7.7 mm on one low-texture row, and from 18.0 to 70.6 on another (few corners: bench/RESULTS.md, Stitching, session 13)
    dense_keyframe_track_min_pairs: 0  # with dense_keyframe_track: a tracked link of fewer pairs than this is not used (the dense link stays); 0 = min_inliers (range [0, 100000])
    dense_link_keypoint_mount: false  # with mount_solve: a frame linked by the dense matcher (weak texture) takes its mount pitch and height from its keypoint pairs (at least min_inliers of them; fitted as on any keypoint link, held near the calibration by the same prior) and its rigid motion from the dense link with that mount taken out; without it a dense frame keeps the calibrated mount and its along-track position carries the vibration's pitch (4-7 mm single-frame jumps on slow rows). On 10 dev rows: rows with a jump over 5 mm 4 -> 1, but the largest errors summed 167.5 -> 189.0 mm (heading): off (bench/RESULTS.md, Stitching, session 17)
    weak_link_inliers: 0  # a keypoint link with fewer RANSAC inliers than this is weak texture: the frame is linked densely to the keyframe instead (vision/weak_texture.py), which keeps rotation but not the frame's mount; 0 = 3 x min_inliers (the default since session 7; 40 or 20 cost the heading on a low-texture row, 27.6 -> 89.9 and 118.7 mm: bench/RESULTS.md, Stitching, session 17) (range [0, 100000])
  detect:
    enabled: true  # run the crack detector during the run
    model: package:crack-yolov8n-seg.onnx  # YOLOv8-seg ONNX model: a path, or package:NAME for one shipped with the software (crack-yolov8n-seg.onnx float, crack-yolov8n-seg.int8.onnx for the Pi)
    confidence: 0.3  # minimum instance confidence (calibrated by the model's <model>.decode.json when it has one) (range [0.0, 1.0])
    min_length_mm: 20.0  # instances shorter than this are not reported (specks, not cracks) (range [0.0, 10000.0])
    edge_mm: 4.0  # nothing is reported this close to the strip's no-data edge (it reads as a crack) (range [0.0, 1000.0])
    threads: 1  # onnxruntime intra-op threads of the on-board detector (range [1, 16])
    queue_size: 4  # strip stretches waiting for the detector before new ones are dropped (range [1, 100])
    multiscale: false  # decode at the scales the model's decode settings were fitted for (several passes per stretch, their mask probabilities averaged: vision.multiscale); false = one pass, as a Pi can afford while driving

sim:
  road:
    seed: 7  # seed of the virtual road
    length_m: 200.0  # length of the virtual road, m (range [1.0, 10000.0])
    width_m: 3.0  # width of the virtual road, m (range [0.5, 20.0])
    resolution_mm: 1.0  # texture resolution, mm per pixel (range [0.25, 5.0])
    photos_dir: null  # folder of road photographs (default: the ones shipped in the repo)
    photo_mm_per_px: 1.0  # ground size of one photograph pixel, mm (range [0.2, 5.0])
    longitudinal_cracks: 3  # synthetic long longitudinal cracks (range [0, 100])
    crack_width_mm: [1.0, 4.0]  # range of synthetic crack widths, mm
    photo_crack_share: 0.2  # share of photo tiles that keep their real crack (the rest are inpainted clean) (range [0.0, 1.0])
  camera:
    model: null  # camera.yaml of the simulated camera (default: built-in)
    tilt_deg: 30.0  # camera tilt from straight down, toward travel (range [0.0, 70.0])
    height_m: 0.6  # camera height above ground, m (range [0.1, 3.0])
    hfov_deg: 70.0  # horizontal field of view (range [20.0, 150.0])
    noise_sigma: 2.0  # sensor noise, DN (0-255) (range [0.0, 50.0])
    motion_blur: true  # blur from speed x exposure
    exposure_drift: 0.08  # relative amplitude of slow exposure changes (range [0.0, 0.9])
    shadows: false  # mottled shadows (trees) over the road
    vibration_pitch_deg: 0.3  # pitch vibration amplitude, degrees (range [0.0, 5.0])
    vibration_height_mm: 2.0  # height vibration amplitude, mm (range [0.0, 50.0])
  motor:
    odometry_scale_bias: 0.015  # relative scale error of simulated odometry (range [-0.1, 0.1])
    odometry_noise_mps: 0.005  # speed noise of simulated odometry (range [0.0, 0.5])
    accel_mps2: 0.5  # acceleration limit of the simulated vehicle (range [0.05, 10.0])
    lateral_wander_m: 0.01  # slow lateral wander of the true path (range [0.0, 0.5])
    heading_wander_deg: 0.2  # slow heading wander of the true path (range [0.0, 10.0])
  truth_dir: null  # where the simulator writes its ground truth
