# Integration scenario: own ship under way, five targets between 20 and 105 m (inside the
# XT32's 120 m instrument range).
seed: 11
origin: {lat: 63.4400, lon: 10.4000}
own_ship:
  heading_deg: 30.0
  speed_mps: 2.0
  waves: {roll_amp_deg: 1.0, pitch_amp_deg: 0.5, heave_amp_m: 0.1, period_s: 6.0}
targets:
  - {id: buoy, class: buoy, position: {range: 25, bearing_deg: 70}}
  - id: motor_boat
    class: motor_boat
    position: {range: 55, bearing_deg: 0}
    course_deg: 120.0
    speed_mps: 3.0
    size: {length: 7.0, width: 2.6, height: 2.6}
  - id: sailing_boat
    class: sailing_boat
    position: {range: 90, bearing_deg: 320}
    course_deg: 45.0
    speed_mps: 1.5
    size: {length: 9.0, width: 3.0, height: 12.0}
  - id: ship
    class: ship
    position: {range: 105, bearing_deg: 60}
    course_deg: 345.0
    speed_mps: 2.0
    size: {length: 32.0, width: 5.5, height: 11.0}   # a small coaster
    reflectivity: 60                                 # white paint, not bare dark steel
  - {id: buoy_far, class: buoy, position: {range: 70, bearing_deg: 130},
     size: {length: 2.0, width: 2.0, height: 3.0}}
water: {return_probability: 0.5, falloff: 1.5, intensity: [1, 8], wave_height_m: 0.3}
spray: {points_per_frame: 30, radius_m: 6.0}
devices:
  - {name: lidar_bow, sim: hesai_xt32, target: "127.0.0.1:2368", gps_target: "127.0.0.1:10112", mount: {x: 2.0, z: -2.5}}
  - {name: gnss, sim: nmea_gnss, target: "127.0.0.1:10111", mount: {x: 0.0, z: -3.0}, rate_hz: 5}
