# Intel RealSense D435 colour stream at 640x480 (typical factory values; read the camera's
# own camera_info when you can); 16UC1 depth is millimetres.
fx: 615.0
fy: 615.0
cx: 320.0
cy: 240.0
width: 640
height: 480
depth_scale: 1000.0
