# Example boat configuration: a Hesai XT32 on the bow mast, a u-blox receiver on USB,
# targets to the chart plotter network by broadcast. Validate with `edge check-config`.
vessel:
  name: my vessel
  waterline_z: 0.0
  hull_box: {min: [-8.0, -2.5, -5.0], max: [3.5, 2.5, 1.0]}

sensors:
  lidar_bow:
    driver: hesai_xt32
    listen: "0.0.0.0:2368"
    max_range_m: 200.0
    gps_listen: "0.0.0.0:10112"   # firmware_configs/hesai_xt32 pushes it (10110 is NMEA out)
    ptc_host: "192.168.1.201"     # reads the unit's own angle calibration at start-up
    rpm: 600
    return_mode: dual             # as firmware_configs/hesai_xt32/settings.yaml sets it
    mount: {x: 2.1, y: 0.0, z: -1.8}
  gnss:
    driver: nmea_gnss
    port: /dev/ttyACM0
    baud: 115200
    pps: /dev/pps0                # the receiver's PPS: disciplines the clock model
    mount: {x: -1.0, y: 0.0, z: -3.2}
  autopilot:                      # attitude, rates (and the EKF's position) from ArduPilot
    driver: mavlink
    port: /dev/ttyACM1            # its USB port (or a TELEM port at SERIALn_PROTOCOL 2)
    baud: 115200
    mount: {x: 0.0, y: 0.0, z: -0.5}   # the autopilot's reference point (its IMU)
  ais:                            # AIS receiver (dAISy, Quark-elec, a transponder's NMEA port)
    driver: ais
    port: /dev/ttyUSB0            # or listen: "0.0.0.0:10113" for its NMEA over UDP
    baud: 38400                   # AIS receivers talk 38400 (IEC 61162-2)
    expire_s: 360                 # a vessel at anchor (3 min reports) kept through one lost report
    expire_moving_s: 90           # one under way: three class B intervals

fusion: {strategy: lidar, master: lidar_bow}
# Mid-level fusion (paper 000, M-ACF) with a stereo pair: add the cameras to `sensors:`
# (each with its calibration) and replace the line above with:
#   sensors:
#     eo_bow:     {driver: camera, url: "http://10.0.0.20/mjpg/video.mjpg", fps: 10,
#                  calibration: /etc/edge/eo_bow.yaml, mount: {x: 2.2, z: -3.2}}
#     stereo_bow: {driver: camera, device: /dev/video0, width: 1280, height: 480,
#                  side_by_side: true, calibration: /etc/edge/stereo_bow.yaml,
#                  timestamps: trigger, trigger: {rate_hz: 10, latency_ms: 30},
#                  mount: {x: 2.2, y: -0.375, z: -3.4}}   # the left eye
# fusion:
#   strategy: mid            # mid -> late without a fresh stereo pair -> lidar -> camera only
#   master: lidar_bow
#   options:
#     cameras: [eo_bow]      # the 2D detector's cameras
#     stereo: stereo_bow     # OpenCV stereo YAML (K1 D1 K2 D2 R T) or two ROS camera_info
#     detector: {plugin: onnx}   # the shipped model unless model: is given
# Early fusion (paper 003) with a radiometric thermal camera (a FLIR Boson/A-series in
# TLinear high resolution: 0.01 K per count) beside the visual one:
#   sensors:
#     ir_bow:     {driver: camera, url: "http://10.0.0.21/stream", fps: 9, mode: thermal16,
#                  calibration: /etc/edge/ir_bow.yaml, mount: {x: 2.2, y: 0.3, z: -3.2}}
# fusion:
#   strategy: early          # early -> early_no_<channel> with a channel dead -> lidar
#   master: lidar_bow
#   options:
#     cameras: [eo_bow]      # the composite's reference (visual) camera
#     thermal: ir_bow
#     composite: {water_k: 285.0}   # the sea temperature, if known (else per frame)

outputs:
  # every burst describes its send instant; TTM carries CPA/TCPA (README "NMEA feed")
  - sink: nmea_udp
    target: "192.168.1.255:10110"
    sentences: [TTM, TLL]
    own_ship: [GGA, RMC, HDT]
    target_rate_hz: 2.0
    risk_cpa_m: null          # null: the tracker's risk_cpa_m / risk_tcpa_s
    risk_tcpa_s: null
    forward_ais: true         # AIS vessels no track matched, relayed as heard
    ais_out: false            # synthetic AIS (type 18, MMSI 199500000 + track id) for AIS-only plotters
    ais_type: 18
    ais_static_interval_s: 30
  # ArduPilot's proximity avoidance (PRX1_TYPE 2): OBSTACLE_DISTANCE at 10 Hz on a second
  # TELEM port (SERIAL2_PROTOCOL 2: the autopilot block above holds the USB one), or UDP
  # (target: "192.168.1.20:14550") to a router such as mavlink-router
  - {sink: mavlink, port: /dev/ttyAMA0, baud: 921600, max_distance_m: 200.0}

# Which source feeds each quantity (default: this order for positions, INS > GNSS compass >
# compass > IMU > course over ground for heading and attitude):
nav: {position: [gnss, autopilot], max_dead_reckoning_error_m: 10.0}

# Other attitude sources: an SBG Ellipse, a GNSS compass over NMEA, gpsd:
#  ins:     {driver: sbg_ellipse, port: /dev/ttyUSB0, baud: 115200, mount: {x: -0.5, z: -1.0}}
#  compass: {driver: nmea_gnss, port: /dev/ttyUSB1, baud: 38400}   # HDT/THS/ROT/PASHR
#  gnss:    {driver: gpsd, server: "127.0.0.1:2947", mount: {x: -1.0, z: -3.2}}

# An Ouster instead of the Hesai is this one block:
#  lidar_bow: {driver: ouster, sensor_host: "192.168.1.202", max_range_m: 200.0,
#              mount: {x: 2.1, y: 0.0, z: -1.8}}

# Cameras (driver "camera"; README "Cameras" lists every option), for example:
#  eo_bow:  {driver: camera, url: "http://192.168.1.210/mjpg/video.mjpg", fps: 15,
#            mount: {x: 2.4, y: 0.0, z: -3.1}}
#  stereo:  {driver: camera, device: /dev/video0, width: 2560, height: 720, fps: 30,
#            side_by_side: true, calibration: /etc/edge/stereo.yaml,
#            timestamps: trigger, trigger: {rate_hz: 30, latency_ms: 20},
#            mount: {x: 2.0, y: 0.0, z: -3.0}}
#  thermal: {driver: camera, url: "http://192.168.1.211/radiometric", mode: thermal16,
#            kelvin_gain: 0.01, mount: {x: 2.4, y: 0.0, z: -3.3}}

# The Kalman tracker (README "Tracking"; every key in edge/config.py TrackerConfig):
# M-of-N confirmation, ARPA's 5-of-10 continuity, collision risk within 100 m in 5 min
tracker: {confirm_hits: 3, confirm_frames: 5, hold_hits: 5, hold_scans: 10, max_age_s: 3.0,
          accel_sigma_mps2: 0.1, risk_cpa_m: 100.0, risk_tcpa_s: 300.0}

recording: {enabled: false, dir: /var/lib/edge/recordings, rotate_mb: 512}

scheduler: {profile: orin_nx_16gb}
status: {file: /run/edge/status.json, interval_s: 1.0}
