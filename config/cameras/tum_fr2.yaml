# TUM RGB-D freiburg2 (Kinect), published intrinsics; depth PNG value / depth_scale = metres.
fx: 520.9
fy: 521.0
cx: 325.1
cy: 249.7
width: 640
height: 480
depth_scale: 5000.0
# TUM's published plumb-bob coefficients [k1, k2, p1, p2, k3] of the freiburg2 colour images
# (the depth is registered to them): frames are undistorted on reading.
distortion: [0.2312, -0.7849, -0.0033, -0.0001, 0.9172]
