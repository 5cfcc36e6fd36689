%YAML 1.2
---
# stereo_bow: the simulated side-by-side stereo pair of the harbour scenarios (the
# stereo_bow device in harbour.yaml), in OpenCV's stereoCalibrate/FileStorage layout:
# x_right = R x_left + T. The simulator renders the right eye baseline_m = 0.75 m to
# starboard of the left one, parallel to it, so R = I and T = (-0.75, 0, 0) m.
# Two 640x480 eyes with fx = fy = 760 px (a 45.6 deg x 35 deg view, an 8 mm lens on a
# 1/3" sensor): at 100 m the disparity is 760 * 0.75 / 100 = 5.7 px, and 64 disparities
# reach down to 8.9 m. The lens of the simulation is ideal, so D1 = D2 = 0.
image_width: 640
image_height: 480
K1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 760., 0., 320., 0., 760., 240., 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
K2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 760., 0., 320., 0., 760., 240., 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -0.75, 0., 0. ]
