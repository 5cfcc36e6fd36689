# Daemon configuration for the built-in harbour scenario (used by `edge demo`).
# The sensor blocks are what a boat would have, pointed at the simulators on loopback.
vessel:
  name: demo vessel
  waterline_z: 0.0          # body origin at the waterline
  hull_box: {min: [-6.0, -2.0, -4.0], max: [3.0, 2.0, 0.5]}

sensors:
  lidar_bow:
    driver: hesai_xt32
    listen: "127.0.0.1:2368"
    max_range_m: 200.0      # past the 120 m spec: large, reflective hulls still return
    gps_listen: "127.0.0.1:10112"  # the sensor's GPS packets; 10110 carries our NMEA output
    mount: {x: 2.0, y: 0.0, z: -2.5}
  camera_bow:
    driver: camera
    url: "http://127.0.0.1:18080/stream"
    fps: 5
    timestamps: trigger     # hardware-triggered from the PPS clock (the simulator aligns)
    trigger: {rate_hz: 5, latency_ms: 30, max_error_ms: 80}
    # a ROS camera_info; relative paths are from the working directory (the repository
    # root here; `edge demo` makes its own configuration's paths absolute)
    calibration: simulators/scenarios/calibration/camera_bow.yaml
    mount: {x: 2.2, y: 0.0, z: -3.2}
  thermal_bow:              # radiometric 640x512 (FLIR TLinear: 16-bit PNG parts, 0.01 K a count)
    driver: camera
    url: "http://127.0.0.1:18082/stream"
    mode: thermal16
    kelvin_gain: 0.01       # K per count ...
    kelvin_offset: 0.0      # ... and K at count 0
    radiometric: true
    fps: 5
    timestamps: trigger     # the bow camera's trigger
    trigger: {rate_hz: 5, latency_ms: 30, max_error_ms: 80}
    calibration: simulators/scenarios/calibration/thermal_bow.yaml
    mount: {x: 2.2, y: 0.3, z: -3.2}
  stereo_bow:               # side-by-side 1280x480, rectified to stereo_bow/left and /right
    driver: camera
    url: "http://127.0.0.1:18081/stream"
    side_by_side: true
    fps: 10
    timestamps: trigger
    trigger: {rate_hz: 10, latency_ms: 30, max_error_ms: 45}
    calibration: simulators/scenarios/calibration/stereo_bow.yaml  # OpenCV K1 D1 K2 D2 R T
    mount: {x: 2.2, y: -0.375, z: -3.4}   # the left eye
  gnss:
    driver: nmea_gnss
    listen: "127.0.0.1:10111"
    mount: {x: 0.0, y: 0.0, z: -3.0}
  ais:                      # AIS receiver (dAISy / Quark-elec NMEA over UDP): vessel MMSIs and names
    driver: ais
    listen: "127.0.0.1:10113"
  autopilot:                # attitude (and the EKF's position) from the autopilot
    driver: mavlink
    listen: "127.0.0.1:14555"  # its telemetry; 14550 is the obstacle sink's (outputs)
    mount: {x: -1.0, y: 0.0, z: -1.5}

fusion:
  strategy: lidar
  master: lidar_bow

perception:
  lidar:
    min_range_m: 3.0
    max_range_m: 200.0
    voxel_m: 0.2
    cluster: {cell_m: 1.0, min_points: 8}

tracker: {gate_m: 8.0, max_age_s: 3.0, confirm_hits: 3, confirm_frames: 5}  # M of N: clutter does not persist

outputs:
  - sink: nmea_udp
    target: "127.0.0.1:10110"
    sentences: [TTM, TLL]
    own_ship: [GGA, RMC, HDT]
    target_rate_hz: 1.0
  - sink: mavlink           # the autopilot's proximity sectors (README "MAVLink to the autopilot")
    target: "127.0.0.1:14550"   # a ground station's default (the simulated autopilot's
                                # telemetry comes in on 14555: sensors.autopilot)
    rate_hz: 10.0

scheduler: {profile: generic_x86}
status: {interval_s: 1.0, sensor_timeout_s: 1.0}
