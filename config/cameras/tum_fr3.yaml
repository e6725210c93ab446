# TUM RGB-D freiburg3 (Asus Xtion), published intrinsics; depth PNG value / depth_scale = metres.
fx: 535.4
fy: 539.2
cx: 320.1
cy: 247.6
width: 640
height: 480
depth_scale: 5000.0
