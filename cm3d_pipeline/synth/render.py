"""Camera images and per-pixel instance ids, drawn with OpenCV from the same boxes the LiDAR sees.

Per camera: the sky (a gradient by ray elevation), then the ground (the bird's-eye colour
raster sampled where each pixel's ray meets z = 0, with a pre-blurred raster for distant
ground, and haze with distance), then the boxes' visible faces in painter's order
(`_painter.paint_order`), each face clipped to the near plane (z > near_m) before projection,
shaded by its normal against the sun (Lambert + ambient) and hazed like the ground. The
instance image is drawn with the same polygons and order: pixel value = the box's instance
(0 for clutter, so a facade in front hides an object behind it).

The ego's ground is flat and its pose planar, so each pixel's ground point in the ego frame
is fixed per camera and computed once.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.boxes import box_corners
from cm3d_pipeline.geometry import invert_transform
from cm3d_pipeline.sensors.records import CameraInfo
from cm3d_pipeline.synth._painter import paint_order
from cm3d_pipeline.synth.config import CameraConfig
from cm3d_pipeline.synth.ground import GroundRaster
from cm3d_pipeline.synth.profiles import GROUND_MATERIALS
from cm3d_pipeline.synth.world import BoxArrays

_SHIFT = 4  # sub-pixel bits for cv2.fillConvexPoly
# faces of `box_corners` (bottom 0-3, top 4-7, counter-clockwise from front-left) and their local normals
_FACES = np.array([[0, 3, 7, 4], [1, 2, 6, 5], [0, 1, 5, 4], [2, 3, 7, 6], [4, 5, 6, 7], [0, 1, 2, 3]])
_LOCAL_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
_HAZE_BGR = np.array([215.0, 205.0, 195.0])
_ZENITH_BGR = np.array([200.0, 140.0, 80.0])
_AMBIENT, _SUN, _FILL, _SKY = 0.30, 0.50, 0.20, 0.12  # face brightness = ambient + sun + fill light + sky light
_EDGE_GAIN = 0.65  # face outlines are drawn darker, so neighbouring faces stay apart


def clip_near(poly: NDArray, near: float) -> NDArray:
    """Sutherland-Hodgman clip of a convex polygon (K, 3) in camera coordinates to z >= near."""
    out = []
    k = len(poly)
    for i in range(k):
        p, q = poly[i], poly[(i + 1) % k]
        p_in, q_in = p[2] >= near, q[2] >= near
        if p_in:
            out.append(p)
        if p_in != q_in:
            a = (near - p[2]) / (q[2] - p[2])
            out.append(p + a * (q - p))
    return np.array(out).reshape(-1, 3)


def _haze(distance: NDArray, far: float) -> NDArray:
    return np.clip((np.asarray(distance) - 30.0) / (far - 30.0), 0.0, 1.0) * 0.65


class CameraRenderer:
    """Renders one camera of the rig; geometry that does not change with the ego pose is cached.

    Args:
        info: the camera's calibration (T_ego_from_camera, K, size).
        cfg: camera settings (near and far planes).
        ground: the ground raster of the scene.
        sun_dir: (3,) unit vector toward the sun, global frame.
    """

    def __init__(self, info: CameraInfo, cfg: CameraConfig, ground: GroundRaster, sun_dir: NDArray) -> None:
        self.info, self.cfg, self.ground = info, cfg, ground
        self.sun_dir = np.asarray(sun_dir, dtype=np.float64)
        fill = np.array([-self.sun_dir[0], -self.sun_dir[1], 0.3])
        self.fill_dir = fill / np.linalg.norm(fill)
        h, w = info.height, info.width
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_cam = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(info.K).T
        rays_ego = rays_cam @ np.asarray(info.T_ego_from_camera)[:3, :3].T
        rays_ego /= np.linalg.norm(rays_ego, axis=-1, keepdims=True)
        cam_z = float(info.T_ego_from_camera[2, 3])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(rays_ego[..., 2] < -1e-6, -cam_z / rays_ego[..., 2], np.inf)
        valid = t < cfg.far_m
        t = np.where(valid, t, 0.0)
        self.ground_xy_ego = np.asarray(info.T_ego_from_camera)[:2, 3] + rays_ego[..., :2] * t[..., None]
        # colour = near * a + far * b + c: blurred raster farther away, haze with distance, sky above
        w_far = np.clip((t - 12.0) / 20.0, 0.0, 1.0)[..., None] * valid[..., None]
        haze = (_haze(t, cfg.far_m) * valid)[..., None]
        elevation = np.clip(rays_ego[..., 2], 0.0, 1.0)[..., None]
        sky = _HAZE_BGR * (1 - elevation) + _ZENITH_BGR * elevation
        self._a = ((1 - w_far) * (1 - haze) * valid[..., None]).astype(np.float32)
        self._b = (w_far * (1 - haze)).astype(np.float32)
        self._c = np.where(valid[..., None], _HAZE_BGR * haze, sky).astype(np.float32)

    def render(self, T_global_from_ego: NDArray, boxes: BoxArrays) -> tuple[NDArray, NDArray]:
        """Draw the image and the instance ids at one ego pose.

        Args:
            T_global_from_ego: (4, 4) ego pose at the image's timestamp.
            boxes: surface boxes at that timestamp (global frame).

        Returns:
            image: (H, W, 3) uint8 BGR.  instances: (H, W) uint16, 0 = background.
        """
        image = self._background(T_global_from_ego)
        instances = np.zeros(image.shape[:2], dtype=np.uint16)
        T_global_from_camera = np.asarray(T_global_from_ego) @ np.asarray(self.info.T_ego_from_camera)
        self._draw_boxes(image, instances, T_global_from_camera, boxes)
        return image, instances

    def _background(self, T_global_from_ego: NDArray) -> NDArray:
        R, t = np.asarray(T_global_from_ego)[:2, :2], np.asarray(T_global_from_ego)[:2, 3]
        xy = self.ground_xy_ego @ R.T + t
        col, row = self.ground.cell_coords(xy)
        terrain = tuple(int(c) for c in GROUND_MATERIALS[0].colour_bgr)
        near = cv2.remap(self.ground.colour, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=terrain)
        far = cv2.remap(self.ground.colour_far, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=terrain)
        out = near * self._a + far * self._b + self._c
        return np.clip(out, 0, 255).astype(np.uint8)

    def _draw_boxes(self, image: NDArray, instances: NDArray, T_global_from_camera: NDArray, boxes: BoxArrays) -> None:
        if len(boxes) == 0:
            return
        cam_pos = T_global_from_camera[:3, 3]
        T_cam = invert_transform(T_global_from_camera)
        corners = box_corners(boxes.centre, boxes.size, boxes.yaw)  # (B, 8, 3)
        dist = np.linalg.norm(boxes.centre - cam_pos, axis=1)
        cand = np.nonzero(dist - 0.5 * np.linalg.norm(boxes.size, axis=1) < self.cfg.far_m)[0]
        drawn: list[tuple[int, list[tuple[NDArray, float]]]] = []
        for b in cand.tolist():
            faces = self._box_faces(b, corners[b], boxes, cam_pos, T_cam)
            if faces:
                drawn.append((b, faces))
        if not drawn:
            return
        idx = np.array([b for b, _ in drawn])
        rects = np.array([_rect(faces) for _, faces in drawn])
        foot = corners[idx, :4, :2]
        for k in paint_order(foot, cam_pos[:2], dist[idx], rects):
            b, faces = drawn[k]
            colour = boxes.colour[b].astype(np.float64)
            for pts, shade in faces:
                bgr = colour * shade[0] + _HAZE_BGR * shade[1]
                cv2.fillConvexPoly(image, pts, tuple(float(c) for c in bgr), lineType=cv2.LINE_AA, shift=_SHIFT)
                edge = colour * shade[0] * _EDGE_GAIN + _HAZE_BGR * shade[1]
                cv2.polylines(image, [pts], True, tuple(float(c) for c in edge), 1, lineType=cv2.LINE_AA, shift=_SHIFT)
                cv2.fillConvexPoly(instances, pts, int(boxes.instance[b]), lineType=cv2.LINE_8, shift=_SHIFT)

    def _box_faces(self, b: int, corners: NDArray, boxes: BoxArrays, cam_pos: NDArray, T_cam: NDArray) -> list:
        """Visible, near-clipped, projected faces of box b: [(int32 points << shift, (gain, haze)), ...]."""
        yaw = float(boxes.yaw[b])
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        normals = _LOCAL_NORMALS @ rot.T
        cam_corners = corners @ T_cam[:3, :3].T + T_cam[:3, 3]
        if cam_corners[:, 2].max() < self.cfg.near_m:
            return []
        K = np.asarray(self.info.K)
        w, h = self.info.width, self.info.height
        out = []
        for f in range(6):
            quad = corners[_FACES[f]]
            centre = quad.mean(axis=0)
            if float(normals[f] @ (cam_pos - centre)) <= 0:
                continue
            poly = clip_near(cam_corners[_FACES[f]], self.cfg.near_m)
            if len(poly) < 3:
                continue
            uv = poly[:, :2] / poly[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            if uv[:, 0].max() < -1 or uv[:, 0].min() > w or uv[:, 1].max() < -1 or uv[:, 1].min() > h:
                continue
            n = normals[f]
            gain = (_AMBIENT + _SUN * max(0.0, float(n @ self.sun_dir)) + _FILL * max(0.0, float(n @ self.fill_dir))
                    + _SKY * max(0.0, float(n[2])))
            haze = float(_haze(np.linalg.norm(centre - cam_pos), self.cfg.far_m))
            pts = np.rint(uv * (1 << _SHIFT)).astype(np.int32)
            out.append((pts, (gain * (1 - haze), haze)))
        return out


def _rect(faces: list) -> NDArray:
    pts = np.concatenate([p for p, _ in faces]) / (1 << _SHIFT)
    return np.array([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()])
