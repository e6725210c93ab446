# Replica as rendered for NICE-SLAM; depth PNG value / depth_scale = metres.
fx: 600.0
fy: 600.0
cx: 599.5
cy: 339.5
width: 1200
height: 680
depth_scale: 6553.5
