# ScanNet depth camera (typical; each scene ships its own intrinsic/intrinsic_depth.txt,
# which the reader prefers); depth PNG value / depth_scale = metres.
fx: 577.59
fy: 578.73
cx: 318.91
cy: 242.68
width: 640
height: 480
depth_scale: 1000.0
