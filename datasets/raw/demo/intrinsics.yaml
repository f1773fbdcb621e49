%YAML 1.2
---
# camera intrinsics, pinhole + radtan distortion; from softpipe simulate
image_width: 640
image_height: 360
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 530.4700621609793, 0., 320.5, 0., 530.4700621609793,
       178.83333333333334, 0., 0., 1. ]
distortion_model: radtan
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.12, -0.25, 0.00050000000000000001, -0.00029999999999999997,
       0.10000000000000001 ]
