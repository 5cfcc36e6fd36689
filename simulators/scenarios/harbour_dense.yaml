# A dense harbour for the LiDAR pipeline's benchmark (issue 14): the frames that matter most
# are the ones full of structure. Own ship entering between two quays at 1.5 m/s, heading east.
# North: a 150 m quay with bollards along its face and a 80 m ship alongside. South: a quay
# with three pontoons running north from it, a dozen boats moored along them. A motor boat
# crossing ahead, two buoys; warehouses behind the quays and the shore all round, as a real
# harbour's frame has them, and three gantry cranes on the north quay. Seen by a simulated Ouster OS1-128 (1024x10) on the bow and a
# Hesai XT32 on the mast. Positions are relative to the own ship at t = 0: {north, east}
# metres; courses true, clockwise from north. Bollards and pontoons are static "quay" solids.
seed: 11
origin: {lat: 63.4380, lon: 10.3950}

own_ship:
  heading_deg: 90.0
  speed_mps: 1.5

targets:
  - {id: quay_north, class: quay, position: {north: 51.0, east: 60.0}, course_deg: 90.0,
     size: {length: 150.0, width: 12.0, height: 1.6}}
  - {id: ship_alongside, class: ship, position: {north: 37.5, east: 70.0}, course_deg: 270.0,
     size: {length: 80.0, width: 14.0, height: 18.0}, surface: dark}
  - {id: quay_south, class: quay, position: {north: -46.0, east: 50.0}, course_deg: 90.0,
     size: {length: 120.0, width: 12.0, height: 1.6}}
  - {id: bollard_0, class: quay, position: {north: 45.4, east: -10.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_1, class: quay, position: {north: 45.4, east: 5.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_2, class: quay, position: {north: 45.4, east: 20.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_3, class: quay, position: {north: 45.4, east: 35.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_4, class: quay, position: {north: 45.4, east: 50.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_5, class: quay, position: {north: 45.4, east: 65.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_6, class: quay, position: {north: 45.4, east: 80.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_7, class: quay, position: {north: 45.4, east: 95.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_8, class: quay, position: {north: 45.4, east: 110.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: bollard_9, class: quay, position: {north: 45.4, east: 125.0}, size: {length: 0.6, width: 0.6, height: 2.3}}
  - {id: pontoon_0, class: quay, position: {north: -25.0, east: 10.0}, course_deg: 0.0, size: {length: 30.0, width: 2.5, height: 0.5}}
  - {id: moored_0, class: motor_boat, position: {north: -33.0, east: 7.05}, course_deg: 0.0, size: {length: 8.0, width: 2.6, height: 2.4}}
  - {id: moored_1, class: sailing_boat, position: {north: -19.0, east: 6.55}, course_deg: 0.0, size: {length: 11.0, width: 3.6, height: 14.3}}
  - {id: moored_2, class: motor_boat, position: {north: -33.0, east: 13.30}, course_deg: 180.0, size: {length: 10.0, width: 3.3, height: 2.4}}
  - {id: moored_3, class: motor_boat, position: {north: -19.0, east: 12.95}, course_deg: 180.0, size: {length: 8.0, width: 2.6, height: 2.4}}
  - {id: pontoon_1, class: quay, position: {north: -25.0, east: 40.0}, course_deg: 0.0, size: {length: 30.0, width: 2.5, height: 0.5}}
  - {id: moored_4, class: sailing_boat, position: {north: -33.0, east: 36.55}, course_deg: 0.0, size: {length: 11.0, width: 3.6, height: 14.3}}
  - {id: moored_5, class: motor_boat, position: {north: -19.0, east: 36.70}, course_deg: 0.0, size: {length: 10.0, width: 3.3, height: 2.4}}
  - {id: moored_6, class: motor_boat, position: {north: -33.0, east: 42.95}, course_deg: 180.0, size: {length: 8.0, width: 2.6, height: 2.4}}
  - {id: moored_7, class: sailing_boat, position: {north: -19.0, east: 43.45}, course_deg: 180.0, size: {length: 11.0, width: 3.6, height: 14.3}}
  - {id: pontoon_2, class: quay, position: {north: -25.0, east: 70.0}, course_deg: 0.0, size: {length: 30.0, width: 2.5, height: 0.5}}
  - {id: moored_8, class: motor_boat, position: {north: -33.0, east: 66.70}, course_deg: 0.0, size: {length: 10.0, width: 3.3, height: 2.4}}
  - {id: moored_9, class: motor_boat, position: {north: -19.0, east: 67.05}, course_deg: 0.0, size: {length: 8.0, width: 2.6, height: 2.4}}
  - {id: moored_10, class: sailing_boat, position: {north: -33.0, east: 73.45}, course_deg: 180.0, size: {length: 11.0, width: 3.6, height: 14.3}}
  - {id: moored_11, class: motor_boat, position: {north: -19.0, east: 73.30}, course_deg: 180.0, size: {length: 10.0, width: 3.3, height: 2.4}}
  - {id: crane_0, class: quay, position: {north: 52.0, east: 15.0}, course_deg: 90.0,
     size: {length: 8.0, width: 6.0, height: 40.0}}
  - {id: crane_1, class: quay, position: {north: 52.0, east: 55.0}, course_deg: 90.0,
     size: {length: 8.0, width: 6.0, height: 40.0}}
  - {id: crane_2, class: quay, position: {north: 52.0, east: 95.0}, course_deg: 90.0,
     size: {length: 8.0, width: 6.0, height: 40.0}}
  - {id: warehouse_n0, class: quay, position: {north: 72.0, east: 0.0}, course_deg: 90.0,
     size: {length: 40.0, width: 20.0, height: 15.0}}
  - {id: warehouse_n1, class: quay, position: {north: 72.0, east: 50.0}, course_deg: 90.0,
     size: {length: 40.0, width: 20.0, height: 12.0}}
  - {id: warehouse_n2, class: quay, position: {north: 74.0, east: 105.0}, course_deg: 90.0,
     size: {length: 50.0, width: 24.0, height: 18.0}}
  - {id: warehouse_s0, class: quay, position: {north: -68.0, east: 10.0}, course_deg: 90.0,
     size: {length: 45.0, width: 18.0, height: 14.0}}
  - {id: warehouse_s1, class: quay, position: {north: -68.0, east: 75.0}, course_deg: 90.0,
     size: {length: 45.0, width: 18.0, height: 12.0}}
  - {id: shore_east, class: quay, position: {north: 0.0, east: 185.0}, course_deg: 0.0,
     size: {length: 300.0, width: 30.0, height: 25.0}}
  - {id: shore_west, class: quay, position: {north: 0.0, east: -90.0}, course_deg: 0.0,
     size: {length: 300.0, width: 30.0, height: 15.0}}
  - {id: crossing_boat, class: motor_boat, position: {north: 25.0, east: 55.0},
     course_deg: 200.0, speed_mps: 3.0}
  - {id: buoy_red, class: buoy, position: {north: -8.0, east: 35.0}, reflectivity: 120}
  - {id: buoy_green, class: buoy, position: {north: 12.0, east: 95.0}, reflectivity: 110}

sea: {hs_m: 0.2, tp_s: 3.5, direction_deg: 200.0, roll_deg: 1.0, pitch_deg: 0.5}
water: {return_probability: 0.5, falloff: 1.5, intensity: [1, 8]}
spray: {points_per_frame: 20, radius_m: 10.0, height_m: 0.6}

devices:
  - name: lidar_bow
    sim: ouster
    target: "127.0.0.1:7502"
    imu_target: "127.0.0.1:7503"
    http: "127.0.0.1:8080"
    mount: {x: 2.0, z: -2.5}
    model: OS1-128
    lidar_mode: 1024x10
    udp_profile_lidar: RNG19_RFL8_SIG16_NIR16
    firmware: v3.1.0
    timestamp_mode: TIME_FROM_SYNC_PULSE_IN
  - name: lidar_mast
    sim: hesai_xt32
    target: "127.0.0.1:2368"
    mount: {x: -1.0, z: -6.0}
  - name: gnss
    sim: nmea_gnss
    target: "127.0.0.1:10111"
    mount: {x: 0.0, z: -3.0}
    rate_hz: 5
