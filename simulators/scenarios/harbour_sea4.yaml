# The built-in demo scenario at sea state 4 ("moderate": Hs 2 m, +-10 deg roll): `edge demo
# --scenario harbour_sea4`. Everything but the sea is as in harbour.yaml.
# Own ship entering a harbour near Trondheim at 2.5 m/s.
# Positions are relative to the own ship at t = 0: {north, east} metres or {range, bearing_deg}
# with a true bearing. Courses are true, clockwise from north. start_time defaults to now.
seed: 7
origin: {lat: 63.4400, lon: 10.4000}

own_ship:
  heading_deg: 90.0
  speed_mps: 2.5

targets:
  - {id: buoy_red, class: buoy, position: {range: 30, bearing_deg: 125}, reflectivity: 120}
  - id: motor_boat
    class: motor_boat
    position: {range: 60, bearing_deg: 45}
    course_deg: 180.0          # crossing ahead, port to starboard
    speed_mps: 4.0
    ais: {mmsi: 257123450, name: SJOLIV, class: B}   # a class B transponder (type 18 + 24)
  - id: sailing_boat
    class: sailing_boat
    position: {range: 90, bearing_deg: 100}
    course_deg: 70.0
    speed_mps: 2.0
  - id: ship
    class: ship
    position: {range: 140, bearing_deg: 65}
    course_deg: 140.0          # oblique to our line of sight
    speed_mps: 3.0
    ais: {mmsi: 257987650, name: NORDIC STAR, class: A, antenna_x: -15.0}  # bridge aft
  - id: quay
    class: quay
    position: {range: 110, bearing_deg: 165}
    course_deg: 90.0           # the quay face runs east-west
  - id: buoy_green
    class: buoy
    position: {range: 50, bearing_deg: 15}
    size: {length: 2.0, width: 2.0, height: 3.5}
    reflectivity: 110

# Sea state 4 presets Hs 2 m, Tp 7.1 s and the own ship's response (+-10 deg roll, +-3.5 deg
# pitch, significant); the buoys ride the waves fully, the hulls as their lengths average.
sea: {sea_state: 4, direction_deg: 200.0}
water: {return_probability: 0.5, falloff: 1.5, intensity: [1, 8]}
spray: {points_per_frame: 30, radius_m: 10.0, height_m: 0.8}   # bow-wave droplets

devices:
  - name: lidar_bow
    sim: hesai_xt32
    target: "127.0.0.1:2368"
    gps_target: "127.0.0.1:10112"
    mount: {x: 2.0, z: -2.5}
    rpm: 600
    return_mode: strongest
  - name: gnss
    sim: nmea_gnss
    target: "127.0.0.1:10111"
    mount: {x: 0.0, z: -3.0}
    rate_hz: 5
  - name: camera_bow
    sim: camera
    listen: "127.0.0.1:18080"   # MJPEG over HTTP, as a network camera serves it
    mount: {x: 2.2, z: -3.2}
    fps: 5
    width: 640
    height: 480
    fx: 500
    fy: 500
    trigger_aligned: true      # frames at whole multiples of 0.2 s of UTC, as a PPS trigger
    latency_ms: 30
  - name: thermal_bow          # the harbour's thermal core beside the bow camera (harbour.yaml)
    sim: camera
    listen: "127.0.0.1:18082"
    mode: thermal16
    mount: {x: 2.2, y: 0.3, z: -3.2}
    fps: 5
    width: 640
    height: 512
    fx: 560
    fy: 560
    netd_k: 0.05
    trigger_aligned: true
    latency_ms: 30
  - name: ais                  # the own ship's AIS receiver (a dAISy box): the ship and the
    sim: ais_transponder       # motor boat transmit; the sailing boat, buoys and quay are dark
    target: "127.0.0.1:10113"
    first_report_within_s: 3.0 # every vessel heard soon after the start, for the demo
  - name: autopilot
    sim: mavlink_autopilot
    target: "127.0.0.1:14555"  # MAVLink 2 to the companion computer, as ArduPilot's telemetry
                               # (14550, a ground station's port, takes the obstacle sink)
    mount: {x: -1.0, z: -1.5}
  - name: stereo_bow           # a side-by-side stereo pair beside the bow camera (calibration/)
    sim: camera
    listen: "127.0.0.1:18081"
    mount: {x: 2.2, y: -0.375, z: -3.4}  # the left eye; the right one baseline_m to starboard
    side_by_side: true
    baseline_m: 0.75
    fps: 10
    width: 640                 # per eye: the stream is 1280x480, left | right
    height: 480
    fx: 760
    fy: 760
    trigger_aligned: true      # triggered with the LiDAR's 10 Hz from the PPS clock
    latency_ms: 30
