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
    gps_listen: "0.0.0.0:10112"   # push dest_gps_port 10112 with firmware_configs: 10110 is NMEA out
    ptc_host: "192.168.1.201"     # reads the unit's own angle calibration at start-up
    rpm: 600
    return_mode: dual
    mount: {x: 2.1, y: 0.0, z: -1.8}
  gnss:
    driver: nmea_gnss
    port: /dev/ttyACM0
    baud: 115200
    mount: {x: -1.0, y: 0.0, z: -3.2}

fusion: {strategy: lidar, master: lidar_bow}

outputs:
  - {sink: nmea_udp, target: "192.168.1.255:10110", sentences: [TTM, TLL], own_ship: [GGA, RMC, HDT]}

# An Ouster instead of the Hesai is this one block:
#  lidar_bow: {driver: ouster, sensor_host: "192.168.1.202", max_range_m: 200.0,
#              mount: {x: 2.1, y: 0.0, z: -1.8}}

recording: {enabled: false, dir: /var/lib/edge/recordings, rotate_mb: 512}

scheduler: {profile: orin_nx_16gb}
status: {file: /run/edge/status.json, interval_s: 1.0}
