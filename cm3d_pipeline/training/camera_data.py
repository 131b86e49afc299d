"""The camera half of a training frame: every camera's image, intrinsics and pose, for the camera students.

Per keyframe, in the log's camera order (`SceneInfo.cameras`; a fixed order, so camera i is the
same camera in every frame of a scene):

- **Image.** Decoded (BGR) and turned to RGB, scaled to fit the camera preset's image width
  (BEVFusion's test-time resize), then cropped to `image_size`: the bottom rows are kept (the
  sky goes), the columns centred. Training adds, per camera, a second resize by a factor drawn
  in `CameraConfig.augment_resize_range`, a random horizontal crop offset and a horizontal
  flip (`augment_flip`), then an in-plane rotation about the window's centre
  (`augment_rotate_deg`; window and rotation are then one bilinear warp). Areas outside the
  resized image are black. The result is normalised with the ImageNet mean and std of RGB
  channels (`IMAGENET_MEAN_RGB`, `IMAGENET_STD_RGB`: (x / 255 - mean) / std), the statistics
  image backbones are usually pre-trained with.
- **Intrinsics.** Resize, crop, flip and rotation are one 3x3 matrix A on pixel coordinates
  (pixel centres at integers, as OpenCV and `view_transform.frustum_points` count them) and the
  network gets `fold_image_augmentation(K, A) = A @ K`, so the augmented image and its K agree exactly.
- **Extrinsics.** T_lidar_from_camera = inv(T_global_from_ego_at_lidar @ T_ego_from_lidar) @
  T_global_from_ego_at_camera @ T_ego_from_camera: the ego moves between the LiDAR and the image
  timestamps, and the LiDAR pose is the keyframe sweep's, the frame the points are in.
- **A missing camera** (the keyframe lists no image of it) gets a zero image and mask False;
  its K and pose are the calibration's with the static extrinsics, so every matrix stays finite.

The first, deterministic stage (decode, RGB, fit-width resize) is what `cache=True` keeps in
memory per frame (images at the preset's width only, uint8): a cached and an uncached sample
are the same. Resizing is `cv2.resize` per image (INTER_AREA to shrink, INTER_LINEAR to grow:
both follow the pixel-centre map to within 0.1 px); crop and flip are array slices.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from cm3d_pipeline.geometry import invert_transform
from cm3d_pipeline.training.camera_config import CameraConfig
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef
from cm3d_pipeline.training.fusion import CameraInputs
from cm3d_pipeline.training.view_transform import fold_image_augmentation

# ImageNet statistics of RGB images scaled to [0, 1] (torchvision's and mmcv's normalisation)
IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class BaseImages:
    """One keyframe's images after the deterministic stage (what the cache holds).

    Attributes:
        cameras: camera names, the log's order.
        images: per camera an (h0, W, 3) uint8 RGB image scaled to the preset width W, or None
            where the keyframe has no image of the camera.
        sizes: (Ncam, 2) int (h0, W) of each scaled image (also for a missing camera).
        K: (Ncam, 3, 3) float64 calibrated intrinsics (the original image's).
        fit_width: (Ncam, 3, 3) float64 pixel map original -> scaled image (`pixel_scale`).
        T_lidar_from_camera: (Ncam, 4, 4) float64, camera (OpenCV axes) to the keyframe LiDAR frame.
    """

    cameras: tuple[str, ...]
    images: tuple[NDArray | None, ...]
    sizes: NDArray
    K: NDArray
    fit_width: NDArray
    T_lidar_from_camera: NDArray

    @property
    def mask(self) -> NDArray:
        """(Ncam,) bool, True where the camera has an image."""
        return np.array([im is not None for im in self.images], dtype=bool)


@dataclass
class CameraFrame:
    """The camera half of one sample, in the model's layout.

    Attributes:
        images: (Ncam, 3, H, W) float32, ImageNet-normalised RGB; zeros for a missing camera.
        intrinsics: (Ncam, 3, 3) float32 K of each network image (augmentation folded in).
        T_lidar_from_camera: (Ncam, 4, 4) float32.
        camera_mask: (Ncam,) bool, False for a missing camera.
        bev_aug: (4, 4) float32, the LiDAR-frame augmentation of the sample's points and boxes
            (identity when none).
        image_aug: (Ncam, 3, 3) float64 A, original pixel -> network pixel (intrinsics = A @ K);
            kept for checks and overlays, not a model input.
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    T_lidar_from_camera: torch.Tensor
    camera_mask: torch.Tensor
    bev_aug: torch.Tensor
    image_aug: NDArray

    @property
    def num_cameras(self) -> int:
        return int(self.images.shape[0])


def pixel_scale(sx: float, sy: float) -> NDArray:
    """(3, 3) the pixel map of a resize by (sx, sy) with pixel centres at integers: u' = sx (u + 0.5) - 0.5."""
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def crop_and_flip(offset_u: int, offset_v: int, flip: bool, width: int) -> NDArray:
    """(3, 3) the pixel map of a crop starting at column offset_u, row offset_v, then an optional
    horizontal flip of the `width`-wide result (u -> width - 1 - u)."""
    A = np.array([[1.0, 0.0, -offset_u], [0.0, 1.0, -offset_v], [0.0, 0.0, 1.0]])
    if flip:
        A = np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A
    return A


def rotation_about_centre(angle_rad: float, image_size: tuple[int, int]) -> NDArray:
    """(3, 3) the pixel map of a rotation by `angle_rad` about the centre of an (H, W) image
    (pixel centres at integers, so the centre is ((W - 1) / 2, (H - 1) / 2))."""
    H, W = image_size
    cu, cv = (W - 1) / 2.0, (H - 1) / 2.0
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, cu - c * cu + s * cv], [s, c, cv - s * cu - c * cv], [0.0, 0.0, 1.0]])


def fit_width_size(width: int, height: int, image_size: tuple[int, int]) -> tuple[int, int]:
    """(h0, W): an image scaled so its width is the network width, aspect ratio kept."""
    W = image_size[1]
    return max(1, int(round(height * W / width))), W


def crop_offsets(resized: tuple[int, int], image_size: tuple[int, int], crop_fraction: float | None) -> tuple[int, int]:
    """(offset_u, offset_v) of the `image_size` window in a resized (h, w) image.

    Rows: the bottom rows (offset h - H; negative pads black rows on top). Columns: centred
    when `crop_fraction` is None, else at that fraction of the free range between
    min(0, w - W) and max(0, w - W) (a narrower image lands anywhere in the window).
    """
    (h, w), (H, W) = resized, image_size
    lo, hi = min(0, w - W), max(0, w - W)
    offset_u = (w - W) // 2 if crop_fraction is None else lo + int(np.floor(crop_fraction * (hi - lo + 1) - 1e-9))
    return int(min(max(offset_u, lo), hi)), h - H


def warp_crop(image: NDArray, size: tuple[int, int], offset_u: int, offset_v: int, flip: bool,
              image_size: tuple[int, int], rotation: NDArray | None = None) -> NDArray:
    """Resize `image` to (h, w) = `size`, take the `image_size` window at (offset_u, offset_v)
    (black outside the resized image), flip it horizontally when asked: what `crop_and_flip`
    and `pixel_scale` describe. With a (3, 3) `rotation` (`rotation_about_centre`) the window and
    the rotation are one bilinear warp of the resized image (so the window's corners show what lies
    beyond it); without, the window is an exact slice."""
    h, w = size
    H, W = image_size
    resized = image if image.shape[:2] == (h, w) else cv2.resize(image, (w, h), interpolation=_interpolation(image.shape[:2], size))
    if rotation is not None:
        window = rotation @ crop_and_flip(offset_u, offset_v, flip, W)
        return cv2.warpAffine(resized, window[:2], (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    out = np.zeros((H, W) + image.shape[2:], dtype=image.dtype)
    u0, v0 = max(0, offset_u), max(0, offset_v)
    u1, v1 = min(w, offset_u + W), min(h, offset_v + H)
    if u1 > u0 and v1 > v0:
        out[v0 - offset_v:v1 - offset_v, u0 - offset_u:u1 - offset_u] = resized[v0:v1, u0:u1]
    return out[:, ::-1] if flip else out


def _interpolation(source: tuple[int, int], target: tuple[int, int]) -> int:
    """INTER_AREA when shrinking (it averages, no aliasing), INTER_LINEAR when growing (INTER_AREA then
    shifts pixel centres by up to a quarter pixel; bilinear keeps `pixel_scale`'s map exactly)."""
    return cv2.INTER_AREA if target[0] <= source[0] and target[1] <= source[1] else cv2.INTER_LINEAR


def normalise_images(images: NDArray) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float32, (x / 255 - mean) / std with the ImageNet statistics."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(torch.float32).div_(255.0)
    x = (x - torch.tensor(IMAGENET_MEAN_RGB)) / torch.tensor(IMAGENET_STD_RGB)
    return x.permute(0, 3, 1, 2).contiguous()


class CameraData:
    """Reads and prepares the camera half of training and prediction frames.

    Args:
        reader: the frames' reader (its logs give images, calibration and poses).
        config: the camera preset (image size, augmentation ranges).
        cache: keep each frame's `BaseImages` in memory after the first read (`data.cache_frames`).

    Picklable into DataLoader workers (each worker fills its own cache).
    """

    def __init__(self, reader: FrameReader, config: CameraConfig, *, cache: bool = False) -> None:
        self.reader = reader
        self.config = config
        self.cache = cache
        self._cache: dict[FrameRef, BaseImages] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    def cameras(self, scene: str) -> tuple[str, ...]:
        """The scene's cameras in the log's order."""
        return tuple(self.reader.log(scene).info.cameras)

    def require_cameras(self, scenes: Sequence[str], model: str) -> None:
        """Raise TrainingDataError naming the first scene whose log declares no camera (a camera model
        would learn from blank images there)."""
        for scene in dict.fromkeys(scenes):
            if not self.cameras(scene):
                raise TrainingDataError(f"scene {scene} ({self.reader.log(scene).path}) has no cameras: a {model} model "
                                        "needs camera images; train centerpoint or leave the scene out")

    def base_images(self, ref: FrameRef) -> BaseImages:
        """Decoded, RGB, fit-width images, K and T_lidar_from_camera of a keyframe (cached when asked).

        Raises:
            TrainingDataError: the frame does not exist; SensorLogError: an image the log lists is
                missing or cannot be decoded (the message names the file, topic and timestamp).
        """
        cached = self._cache.get(ref)
        if cached is not None:
            return cached
        log = self.reader.log(ref.scene)
        if not 0 <= ref.frame < log.num_keyframes:
            raise TrainingDataError(f"frame {ref}: scene {ref.scene} has {log.num_keyframes} keyframes")
        T_global_from_ego, at_camera = log.keyframe_poses(ref.frame)
        T_ego_from_lidar = np.asarray(log.T_ego_from_lidar, dtype=np.float64)
        T_lidar_from_global = invert_transform(np.asarray(T_global_from_ego, dtype=np.float64) @ T_ego_from_lidar)
        T_lidar_from_ego = invert_transform(T_ego_from_lidar)
        cameras = tuple(log.info.cameras)
        images: list[NDArray | None] = []
        sizes, Ks, fits, Ts = [], [], [], []
        for cam in cameras:
            info = log.cameras[cam]
            h0, W = fit_width_size(info.width, info.height, self.config.image_size)
            sizes.append((h0, W))
            Ks.append(np.asarray(info.K, dtype=np.float64))
            fits.append(pixel_scale(W / info.width, h0 / info.height))
            T_ego_from_camera = np.asarray(info.T_ego_from_camera, dtype=np.float64)
            if cam in at_camera:
                bgr = log.decode_image(log.camera_image(ref.frame, cam))
                small = cv2.resize(bgr, (W, h0), interpolation=_interpolation(bgr.shape[:2], (h0, W)))
                images.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
                Ts.append(T_lidar_from_global @ np.asarray(at_camera[cam], dtype=np.float64) @ T_ego_from_camera)
            else:
                images.append(None)
                Ts.append(T_lidar_from_ego @ T_ego_from_camera)  # never read by the model; finite
        base = BaseImages(cameras, tuple(images), np.array(sizes, dtype=np.int64).reshape(-1, 2),
                          np.array(Ks).reshape(-1, 3, 3), np.array(fits).reshape(-1, 3, 3), np.array(Ts).reshape(-1, 4, 4))
        if self.cache:
            self._cache[ref] = base
        return base

    def frame(self, ref: FrameRef, rng: np.random.Generator | None = None, bev_aug: NDArray | None = None) -> CameraFrame:
        """The camera half of a sample.

        Args:
            ref: the keyframe.
            rng: draws the image augmentation (per camera, in camera order: resize factors, crop
                fractions, flips, rotations, all drawn even where a switch is off or a camera is missing);
                None gives the test-time images (fit width, bottom rows, centred, no flip).
            bev_aug: (4, 4) the LiDAR-frame augmentation of the sample; None = identity.
        """
        base = self.base_images(ref)
        c = self.config
        n = len(base.cameras)
        H, W = c.image_size
        if rng is not None:
            factors = rng.uniform(*c.augment_resize_range, n)
            fractions = rng.random(n)
            flips = (rng.random(n) < 0.5) & c.augment_flip
            angles = np.deg2rad(rng.uniform(*c.augment_rotate_deg, n))
        images = np.zeros((n, H, W, 3), np.uint8)
        image_aug = np.zeros((n, 3, 3))
        for i, image in enumerate(base.images):
            h0 = int(base.sizes[i, 0])
            if rng is None:
                size, fraction, flip, angle = (h0, W), None, False, 0.0
            else:
                size = (max(1, int(round(h0 * factors[i]))), max(1, int(round(W * factors[i]))))
                fraction, flip, angle = float(fractions[i]), bool(flips[i]), float(angles[i])
            offset_u, offset_v = crop_offsets(size, (H, W), fraction)
            # original -> fit-width image -> second resize -> window -> flip -> rotation
            rotation = rotation_about_centre(angle, (H, W)) if angle else None
            window = crop_and_flip(offset_u, offset_v, flip, W)
            if rotation is not None:
                window = rotation @ window
            image_aug[i] = window @ pixel_scale(size[1] / W, size[0] / h0) @ base.fit_width[i]
            if image is not None:
                images[i] = warp_crop(image, size, offset_u, offset_v, flip, (H, W), rotation)
        K = fold_image_augmentation(torch.from_numpy(base.K), torch.from_numpy(image_aug))
        mask = torch.from_numpy(base.mask)
        pixels = normalise_images(images) * mask[:, None, None, None].to(torch.float32)
        aug = torch.eye(4) if bev_aug is None else torch.as_tensor(np.asarray(bev_aug), dtype=torch.float32)
        return CameraFrame(pixels, K.to(torch.float32), torch.from_numpy(base.T_lidar_from_camera).to(torch.float32), mask,
                           aug, image_aug)


def collate_cameras(frames: Sequence[CameraFrame]) -> CameraInputs:
    """Stack samples' camera halves into CameraInputs; frames with fewer cameras are padded
    with zero images, identity matrices and mask False (scenes of other rigs share a batch).

    Raises:
        TrainingDataError: no frames, or images of different sizes.
    """
    if not frames:
        raise TrainingDataError("collate_cameras: no frames")
    sizes = {tuple(f.images.shape[-2:]) for f in frames}
    if len(sizes) != 1:
        raise TrainingDataError(f"collate_cameras: the frames' images have different sizes {sorted(sizes)}")
    (H, W), = sizes
    B, N = len(frames), max(f.num_cameras for f in frames)
    images = torch.zeros(B, N, 3, H, W)
    intrinsics = torch.eye(3).repeat(B, N, 1, 1)
    T = torch.eye(4).repeat(B, N, 1, 1)
    mask = torch.zeros(B, N, dtype=torch.bool)
    for b, f in enumerate(frames):
        n = f.num_cameras
        images[b, :n], intrinsics[b, :n], T[b, :n], mask[b, :n] = f.images, f.intrinsics, f.T_lidar_from_camera, f.camera_mask
    return CameraInputs(images, intrinsics, T, torch.stack([f.bev_aug for f in frames]), mask)
