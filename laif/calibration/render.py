"""Synthetic views of the board: what a camera with given intrinsics and distortion sees from a known pose.

Each output pixel is traced back: undistorted (the inverse of the
Brown-Conrady model, solved on a 2-px grid and interpolated, within 0.002 px),
through the inverse homography of the board plane ``[r1 r2 t]`` onto the
board, and looked up in the generated board image (bilinear). The view is traced at ``supersample`` x the output
resolution and averaged down (the pixel's area, so edges are anti-aliased as a
real sensor integrates them), then blurred (optics) and given Gaussian noise
(seeded), with the board's black and white at ``black``/``white`` grey levels.

The tests use it to recover known intrinsics and a known hand-eye transform;
``laif calibrate render`` writes such views for a dry run of the commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from laif.calibration.board import Board
from laif.calibration.camera import camera_matrix, distortion
from laif.calibration.transforms import Transform
from laif.common.messages import CameraIntrinsics


@dataclass(frozen=True)
class RenderSettings:
    """How the synthetic camera images: anti-aliasing, optics blur, sensor noise, exposure."""

    supersample: int = 2
    blur_sigma_px: float = 0.7
    noise_std: float = 2.0
    black: float = 25.0
    white: float = 225.0
    background: float = 110.0
    pixels_per_square: int = 160


class Renderer:
    """Renders one board seen by one camera; the undistortion of the pixel grid is computed once."""

    def __init__(self, board: Board, intrinsics: CameraIntrinsics, settings: RenderSettings | None = None) -> None:
        self.board = board
        self.intrinsics = intrinsics
        self.settings = settings or RenderSettings()
        s = self.settings.supersample
        width, height = intrinsics.width_px * s, intrinsics.height_px * s
        # Centres of the sub-pixels in output pixel coordinates (output pixel centres at integers).
        u = (np.arange(width) + 0.5) / s - 0.5
        v = (np.arange(height) + 0.5) / s - 0.5
        normalised = _undistorted_grid(intrinsics, u, v).astype(np.float32).reshape(2, height, width)
        self._rays = normalised  # (2, H, W): the ray (x, y, 1) of each sub-pixel
        # The extent of each column's and row's rays, to trace only the part of the image the board covers.
        self._column_x = normalised[0].min(axis=0), normalised[0].max(axis=0)
        self._row_y = normalised[1].min(axis=1), normalised[1].max(axis=1)
        texture = board.image(self.settings.pixels_per_square).astype(np.float32) / 255.0
        self._texture = (self.settings.black + (self.settings.white - self.settings.black) * texture).astype(np.float32)
        self._margin = self.settings.pixels_per_square // 2

    def render(self, camera_from_board: Transform, seed: int = 0) -> NDArray[np.uint8]:
        """A grey (H, W) uint8 image of the board at ``camera_from_board`` (T_camera_board, board points -> camera)."""
        s = self.settings.supersample
        rotation, translation = camera_from_board[:3, :3], camera_from_board[:3, 3]
        homography = np.column_stack([rotation[:, 0], rotation[:, 1], translation])  # board (x, y, 1) -> ray
        image = np.full((self.intrinsics.height_px, self.intrinsics.width_px), self.settings.background, np.float32)
        region = self._region(homography)
        if region is not None:
            (r0, r1), (c0, c1) = region
            x, y = self._rays[0, r0 * s : r1 * s, c0 * s : c1 * s], self._rays[1, r0 * s : r1 * s, c0 * s : c1 * s]
            a = np.linalg.inv(homography).astype(np.float32)
            board_h = [a[i, 0] * x + a[i, 1] * y + a[i, 2] for i in range(3)]
            w = board_h[2]
            scale = self.settings.pixels_per_square / self.board.settings.square_m
            with np.errstate(divide="ignore", invalid="ignore"):
                depth_scale = np.where(w > 1e-9, np.float32(scale) / w, np.float32(np.nan))
                offset = np.float32(self._margin - 0.5)
                map_x = offset + board_h[0] * depth_scale
                map_y = offset + board_h[1] * depth_scale
            map_x[np.isnan(map_x)] = -1e6  # behind the camera: the background
            map_y[np.isnan(map_y)] = -1e6
            fine = cv2.remap(
                self._texture,
                map_x,
                map_y,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=float(self.settings.background),
            )
            image[r0:r1, c0:c1] = cv2.resize(fine, (c1 - c0, r1 - r0), interpolation=cv2.INTER_AREA)
        if self.settings.blur_sigma_px > 0.0:
            image = cv2.GaussianBlur(image, (0, 0), self.settings.blur_sigma_px)
        rng = np.random.default_rng(seed)
        image = image + rng.normal(0.0, self.settings.noise_std, image.shape)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)

    def _region(self, homography: NDArray[np.float64]) -> tuple[tuple[int, int], tuple[int, int]] | None:
        """Output rows and columns (start, stop) that can show the board image, None if none; all if unsure."""
        height, width = self.intrinsics.height_px, self.intrinsics.width_px
        extent = self._margin / self.settings.pixels_per_square * self.board.settings.square_m
        size_x, size_y = self.board.settings.size_m
        outline = np.array(
            [
                [-extent, -extent, 1.0],
                [size_x + extent, -extent, 1.0],
                [size_x + extent, size_y + extent, 1.0],
                [-extent, size_y + extent, 1.0],
            ]
        )
        corners = outline @ homography.T  # the board image's corners in the camera frame
        if np.any(corners[:, 2] <= 1e-6):  # partly behind the camera: trace everything
            return (0, height), (0, width)
        x, y = corners[:, 0] / corners[:, 2], corners[:, 1] / corners[:, 2]
        columns = np.flatnonzero((self._column_x[1] >= x.min()) & (self._column_x[0] <= x.max()))
        rows = np.flatnonzero((self._row_y[1] >= y.min()) & (self._row_y[0] <= y.max()))
        if columns.size == 0 or rows.size == 0:
            return None
        s, pad = self.settings.supersample, 3
        return (
            (max(0, rows[0] // s - pad), min(height, rows[-1] // s + 1 + pad)),
            (max(0, columns[0] // s - pad), min(width, columns[-1] // s + 1 + pad)),
        )

    def project(self, camera_from_board: Transform) -> NDArray[np.float64]:
        """The true pixels of every board corner (N, 2) at ``camera_from_board`` (the ground truth of a view)."""
        rvec = cv2.Rodrigues(camera_from_board[:3, :3])[0]
        pixels, _ = cv2.projectPoints(
            self.board.corner_points(),
            rvec,
            camera_from_board[:3, 3],
            camera_matrix(self.intrinsics),
            distortion(self.intrinsics),
        )
        return pixels.reshape(-1, 2)


#: Spacing (output pixels) of the grid on which the inverse distortion is solved and then interpolated
#: bilinearly: the distortion is smooth, so the interpolation errs by less than 0.002 px (0.015 px in the
#: image corners, where the ZED 2's distortion bends most).
UNDISTORT_STEP_PX = 2


def _undistorted_grid(
    intrinsics: CameraIntrinsics, u: NDArray[np.float64], v: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Normalised undistorted coordinates (2, len(v) * len(u)) of the pixels ``u`` x ``v`` (row-major)."""
    k = camera_matrix(intrinsics)
    if not np.any(distortion(intrinsics)):
        xs, ys = (u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1]
        return np.stack([np.tile(xs, len(v)), np.repeat(ys, len(u))])
    step = UNDISTORT_STEP_PX
    nodes_u = np.arange(np.floor(u[0]) - step, u[-1] + 2 * step, step)
    nodes_v = np.arange(np.floor(v[0]) - step, v[-1] + 2 * step, step)
    nodes = np.stack(np.meshgrid(nodes_u, nodes_v), axis=-1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-13)
    coarse = cv2.undistortPoints(nodes, k, distortion(intrinsics), criteria=criteria)
    coarse = coarse.reshape(len(nodes_v), len(nodes_u), 2)
    # Bilinear interpolation, separable: the cell and the fraction of every column and row.
    fu = (u - nodes_u[0]) / step
    fv = (v - nodes_v[0]) / step
    iu, iv = np.floor(fu).astype(int), np.floor(fv).astype(int)
    au, av = (fu - iu)[None, :, None], (fv - iv)[:, None, None]
    rows = (1 - au) * coarse[:, iu] + au * coarse[:, iu + 1]  # every node row at the wanted columns
    grid = (1 - av) * rows[iv] + av * rows[iv + 1]
    return grid.reshape(-1, 2).T


def intrinsics_views(
    board: Board,
    intrinsics: CameraIntrinsics,
    count: int = 15,
    seed: int = 0,
    distance_m: tuple[float, float] = (0.3, 0.5),
    tilt_deg: float = 40.0,
) -> list[Transform]:
    """``count`` board poses (T_camera_board) as a person shows a board to a camera for calibration.

    The board's centre is placed over a grid of image positions (centre,
    edges, corners), at ``distance_m`` along the ray, facing the camera, then
    tilted by up to ``tilt_deg`` about a random axis in its plane and turned
    about its normal.
    """
    rng = np.random.default_rng(seed)
    k_inv = np.linalg.inv(camera_matrix(intrinsics))
    width, height = intrinsics.width_px, intrinsics.height_px
    spots = [
        (0.5, 0.5),
        (0.25, 0.25),
        (0.75, 0.25),
        (0.25, 0.75),
        (0.75, 0.75),
        (0.5, 0.25),
        (0.5, 0.75),
        (0.25, 0.5),
        (0.75, 0.5),
        (0.35, 0.4),
        (0.65, 0.6),
        (0.35, 0.65),
        (0.65, 0.35),
    ]
    views: list[Transform] = []
    for i in range(count):
        fx, fy = spots[i % len(spots)]
        ray = k_inv @ np.array([fx * width, fy * height, 1.0])
        ray /= np.linalg.norm(ray)
        centre = ray * rng.uniform(*distance_m)
        # Facing the camera (board z along the ray, board x near the image's x), then tilted and turned.
        x_axis = np.cross([0.0, 1.0, 0.0], ray)
        x_axis /= np.linalg.norm(x_axis)
        facing = np.column_stack([x_axis, np.cross(ray, x_axis), ray])
        axis_angle = rng.uniform(0.0, 2.0 * np.pi)
        tilt = np.radians(rng.uniform(0.3, 1.0) * tilt_deg) * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
        spin = np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)])
        rotation = facing @ cv2.Rodrigues(tilt)[0] @ cv2.Rodrigues(spin)[0]
        transform = np.eye(4)
        transform[:3, :3] = rotation
        transform[:3, 3] = centre - rotation @ board.settings.centre_m
        views.append(transform)
    return views
