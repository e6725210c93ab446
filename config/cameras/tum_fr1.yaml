# TUM RGB-D freiburg1 (Kinect), published intrinsics; depth PNG value / depth_scale = metres.
fx: 517.3
fy: 516.5
cx: 318.6
cy: 255.3
width: 640
height: 480
depth_scale: 5000.0
