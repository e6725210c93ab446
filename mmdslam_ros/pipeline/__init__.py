"""`mmdslam run`: SLAM on a dataset folder or bag, through the nodes or in plain Python.

Two paths over the same cores (DESIGN §1), one module per job:

- `plain`: `run_slam` feeds a sequence straight to the Tracker and Mapper (no DDS);
- `ros`: `run_ros` replays a bag through the tracker node here and the mapper node in
  its own process, over loopback DDS (`ensure_bag` converts a folder first);
- `in_process`: `InProcessSlam`, both nodes on one executor (integration tests);
- `outputs`: `write_outputs` (ATE, trajectory, results.json, PLY) and `summary_text`;
- `render_metrics`: PSNR / SSIM of renders at ground-truth poses;
- `cli`: the `mmdslam run` options and dispatch.

Nothing is imported here, so loading one part never loads the others.
"""
