# An ArduPilot boat at 8 m/s turning 6 deg/s and rolling +-8 deg at 0.15 Hz (issue 10's
# motion case), its autopilot speaking MAVLink 2 to a ground-station port; GPS antenna aft.
seed: 10
origin: {lat: 63.4400, lon: 10.4000, alt: 40.0}
own_ship:
  heading_deg: 350.0
  speed_mps: 8.0
  turn_rate_deg_s: 6.0
  waves: {roll_amp_deg: 8.0, pitch_amp_deg: 3.0, heave_amp_m: 0.5, period_s: 6.667}
targets:
  - {id: buoy, class: buoy, position: {range: 40, bearing_deg: 20}}
devices:
  - {name: autopilot, sim: mavlink_autopilot, target: "127.0.0.1:14555",
     mount: {x: -1.5, y: 0.4, z: -2.2}, rate_hz: 25, fix_type: 3, satellites: 16}
