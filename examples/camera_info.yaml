# ROS camera_info (the format svt-calibrate writes). This one is the reference camera of the simulation:
# 640x480, 70 deg horizontal field of view (fx = fy = 457.007 px), no distortion. On a real drone replace it with
# the calibration of your own camera (svt-calibrate); a resolution other than camera.width x camera.height is an
# error at start.
image_width: 640
image_height: 480
camera_name: svt_reference_640x480
camera_matrix:
  rows: 3
  cols: 3
  data: [457.0073621574767, 0.0, 320.0, 0.0, 457.0073621574767, 240.0, 0.0, 0.0, 1.0]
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
  data: [457.0073621574767, 0.0, 320.0, 0.0, 0.0, 457.0073621574767, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
