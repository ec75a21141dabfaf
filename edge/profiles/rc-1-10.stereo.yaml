%YAML:1.0
---
# Stereo rig of the rc-1-10 profile (a small 0.10 m baseline 720p stereo camera), OpenCV
# FileStorage format. Conventions as in ads-dv.stereo.yaml.
image_width: 1280
image_height: 720
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 600., 0., 640., 0., 600., 360., 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 600., 0., 640., 0., 600., 360., 0., 0., 1. ]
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
   data: [ -0.10, 0., 0. ]
mount_xyz_m: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ 0.12, 0.05, 0.15 ]
mount_pitch_rad: 0.10
