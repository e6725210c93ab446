# TUM RGB-D freiburg2 (Kinect), published intrinsics; depth PNG value / depth_scale = metres.
fx: 520.9
fy: 521.0
cx: 325.1
cy: 249.7
width: 640
height: 480
depth_scale: 5000.0
