%YAML:1.0
---
# Stereo rig of the ads-dv profile, OpenCV FileStorage format (as cv2.stereoCalibrate writes it).
# Left camera = reference (x right, y down, z forward). R, T map left-camera points into the right
# camera, X_right = R X_left + T, so a 0.30 m baseline gives T = [-0.30, 0, 0]. mount_* place the left camera in the
# car frame (x forward, y left, z up, origin at the centre of gravity on the ground).
image_width: 1920
image_height: 1080
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1000., 0., 960., 0., 1000., 540., 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1000., 0., 960., 0., 1000., 540., 0., 0., 1. ]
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
   data: [ -0.30, 0., 0. ]
mount_xyz_m: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ 0.40, 0.15, 1.00 ]
mount_pitch_rad: 0.08
