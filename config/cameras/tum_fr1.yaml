# TUM RGB-D freiburg1 (Kinect), published intrinsics; depth PNG value / depth_scale = metres.
fx: 517.3
fy: 516.5
cx: 318.6
cy: 255.3
width: 640
height: 480
depth_scale: 5000.0
# TUM's published plumb-bob coefficients [k1, k2, p1, p2, k3] of the freiburg1 colour images
# (the depth is registered to them): frames are undistorted on reading.
distortion: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
