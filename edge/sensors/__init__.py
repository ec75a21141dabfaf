"""What the car's sensors send and how it is read: the detection and IMU message schemas with
their bounded decoders (`detections`, `imu`, `payload`) and stereo triangulation of cone
detections (`stereo`).
"""
