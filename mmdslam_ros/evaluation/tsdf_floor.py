"""The map floor: a TSDF fused at the ground-truth poses, scored on a run's held-out views.

A truncated signed distance volume with a colour per voxel (KinectFusion, Newcombe et al.
2011; fused by Open3D's `VoxelBlockGrid`) is the plainest dense RGB-D map. Views are drawn
from its marching-cubes mesh, ray cast by Open3D's `RaycastingScene` (Embree), colour
interpolated from the mesh's vertices: the volume's own `ray_cast` can stall on the CPU
(Open3D issue #6821; seen here on a second volume in one process).
Fused at the true poses it has no tracking error, so a Gaussian map that cannot beat it
on the same views does not earn its training. `mmdslam run --tsdf-floor` fuses every
frame of the run that has a ground-truth pose and is not one of its held-out views, ray
casts each held-out view at its ground-truth pose, and scores the casts as the run's own
renders are scored (PSNR over the pixels with valid depth, SSIM over the whole image; a
pixel no ray hits stays black).

Open3D is a reference here, never used by the SLAM system: `pip install open3d-cpu==0.20.0`
(Debian also needs `libusb-1.0-0`).
"""
from __future__ import annotations

import time

import numpy as np

VOXEL_M = 0.01          # voxel edge (m); the truncation is Open3D's default 8 voxels
DEPTH_MAX_M = 4.0       # depth beyond this is not fused (Kinect-class sensors)
BLOCK_COUNT = 40000     # initial hash capacity (blocks of 16^3 voxels); it grows as needed
INSTALL_HINT = 'pip install open3d-cpu==0.20.0 (on Debian also apt install libusb-1.0-0)'


def import_open3d():
    """Return (the open3d module, '') or (None, why it cannot be imported)."""
    try:
        import open3d
    except (ImportError, OSError) as exc:   # OSError: a shared library (libusb) missing
        return None, str(exc)
    return open3d, ''


class TSDFMap:
    """A coloured TSDF volume on the CPU: integrate RGB-D frames, ray cast colour images."""

    def __init__(self, o3d, voxel: float = VOXEL_M, depth_max: float = DEPTH_MAX_M):
        core = o3d.core
        self._o3d, self._core = o3d, core
        self.voxel, self.depth_max = float(voxel), float(depth_max)
        self.frames = 0
        self._mesh = None   # (RaycastingScene, triangles, vertex colours, positions), cached
        f32 = core.float32
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=('tsdf', 'weight', 'color'), attr_dtypes=(f32, f32, f32),
            attr_channels=(1, 1, 3), voxel_size=self.voxel, block_resolution=16,
            block_count=BLOCK_COUNT, device=core.Device('CPU:0'))

    def _K(self, camera):
        K = np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy],
                      [0.0, 0.0, 1.0]])
        return self._core.Tensor(K, self._core.float64)

    def integrate(self, color: np.ndarray, depth: np.ndarray, camera, T_wc: np.ndarray) -> None:
        """Fuse one frame: colour [H, W, 3] uint8 RGB, depth [H, W] metres (0 invalid)."""
        geo, core = self._o3d.t.geometry, self._core
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        d = geo.Image(np.ascontiguousarray(depth))
        c = geo.Image(np.ascontiguousarray(color, dtype=np.float32) / 255.0)
        K, ext = self._K(camera), core.Tensor(np.linalg.inv(T_wc))
        blocks = self._grid.compute_unique_block_coordinates(d, K, ext, 1.0, self.depth_max)
        self._grid.integrate(blocks, d, c, K, K, ext, 1.0, self.depth_max)
        self.frames += 1
        self._mesh = None

    def _scene(self):
        if self._mesh is None:
            mesh = self._grid.extract_triangle_mesh(weight_threshold=1.0)
            scene = self._o3d.t.geometry.RaycastingScene()
            if mesh.triangle.indices.shape[0] > 0:
                scene.add_triangles(mesh)
            colors = (mesh.vertex.colors.numpy() if 'colors' in mesh.vertex
                      else np.zeros((0, 3), np.float32))
            self._mesh = (scene, mesh.triangle.indices.numpy(), colors,
                          mesh.vertex.positions.numpy())
        return self._mesh

    def render(self, camera, T_wc: np.ndarray) -> np.ndarray:
        """Colour [H, W, 3] uint8 seen from `T_wc` (black where no ray meets the surface)."""
        blank = np.zeros((camera.height, camera.width, 3), np.uint8)
        if self.frames == 0:
            return blank
        scene, triangles, colors, _ = self._scene()
        if len(triangles) == 0:
            return blank
        rays = scene.create_rays_pinhole(self._K(camera),
                                         self._core.Tensor(np.linalg.inv(T_wc)),
                                         camera.width, camera.height)
        hit = scene.cast_rays(rays)
        ids = hit['primitive_ids'].numpy().astype(np.int64)
        uv = hit['primitive_uvs'].numpy().astype(np.float64)
        ok = ids != scene.INVALID_ID
        color = interpolate(triangles, colors, np.where(ok, ids, 0), uv) * ok[..., None]
        return np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)


def interpolate(triangles: np.ndarray, values: np.ndarray, ids: np.ndarray,
                uv: np.ndarray) -> np.ndarray:
    """Per-vertex `values` [V, C] at the ray hits: triangle `ids` [...] and Embree's
    barycentric (u, v) [..., 2], the point (1 - u - v) p0 + u p1 + v p2."""
    corners = triangles[ids]                                        # [..., 3]
    w = np.stack([1.0 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)
    return (values[corners] * w[..., None]).sum(axis=-2)


def map_floor(o3d, sequence, n_frames: int, held_out: list[int],
              voxel: float = VOXEL_M) -> dict:
    """Fuse the frames [0, n_frames) with a ground-truth pose that are not `held_out`, at
    that pose; score a ray cast of each held-out frame at its ground-truth pose.

    Returns:
        tsdf_psnr_db, tsdf_ssim (means over the scored views), their per-frame lists,
        frames fused and scored, the voxel size and the seconds it took.
    """
    from mmdslam_ros.datasets.sequence import readable_frames
    from mmdslam_ros.evaluation.image_metrics import psnr, ssim
    t0 = time.perf_counter()
    held = sorted(set(int(i) for i in held_out))
    tsdf = TSDFMap(o3d, voxel)
    fuse = sorted(set(range(n_frames)) - set(held))
    for _, frame in readable_frames(sequence, fuse):     # unreadable frames: skipped
        if frame.gt_pose is not None:
            tsdf.integrate(frame.color, frame.depth, frame.camera, frame.gt_pose)
    psnrs, ssims = [], []
    for _, frame in readable_frames(sequence, held):
        if frame.gt_pose is None:
            continue
        cast = tsdf.render(frame.camera, frame.gt_pose)
        mask = frame.depth > 0
        psnrs.append(float(psnr(cast, frame.color, mask=mask if mask.any() else None)))
        ssims.append(float(ssim(cast, frame.color)))
    return {'tsdf_psnr_db': float(np.mean(psnrs)) if psnrs else None,
            'tsdf_ssim': float(np.mean(ssims)) if ssims else None,
            'tsdf_psnr_per_frame': psnrs, 'frames_fused': tsdf.frames,
            'frames_scored': len(psnrs), 'voxel_m': tsdf.voxel,
            'seconds': time.perf_counter() - t0}
