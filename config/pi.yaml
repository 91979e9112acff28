# The vehicle's config: real drivers on a Raspberry Pi (installed as /etc/rover/rover.yaml,
# see docs/daemon.md). Keys not given here keep the defaults documented in config/rover.yaml.
vehicle:
  id: rover01            # vehicle identifier, used in bundle names and uploads
camera:
  backend: picamera2     # the Pi camera through picamera2
  calibration: /etc/rover/camera.yaml   # K, dist, tilt_deg, height_m from `rover calibrate`
  width: 800             # frame size, px
  height: 600
  fps: 10.0              # capture rate
  exposure_us: 2000      # short fixed exposure: 0.5 m/s x 2 ms = 1 mm of motion blur
  analogue_gain: 4.0     # fixed gain (no auto exposure: frames must match for stitching)
motor:
  backend: serial        # the real controller
  port: /dev/ttyAMA0     # Pi UART (dialout group)
  baud: 115200
  failsafe_timeout_s: 0.3
operator:
  button:
    backend: gpio        # start/stop button on a GPIO pin (gpio group)
    pin: 17
  console:
    backend: serial      # USB gadget serial console for a phone/laptop terminal
    port: /dev/ttyGS0
pose:
  imu: none              # fixed heading (no IMU fitted)
run:
  speed_mps: 0.5
  distance_m: 0.0        # drive until the operator stops
  out_dir: /var/lib/rover/runs   # the service's StateDirectory
  min_free_mb: 500.0
