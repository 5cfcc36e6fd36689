# thermal_bow: the simulated thermal camera of the harbour scenarios (the thermal_bow device in
# harbour.yaml: 640x512, fx = fy = 560 px, a 6.8 mm lens on a 12 um core, ~60 deg across;
# principal point at the image centre, no distortion), as ROS camera_calibration writes a
# camera_info YAML.
image_width: 640
image_height: 512
camera_name: thermal_bow
camera_matrix:
  rows: 3
  cols: 3
  data: [560.0, 0.0, 320.0, 0.0, 560.0, 256.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [560.0, 0.0, 320.0, 0.0, 0.0, 560.0, 256.0, 0.0, 0.0, 0.0, 1.0, 0.0]
