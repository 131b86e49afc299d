"""Training the camera students: camera data geometry under image and BEV augmentation, missing
cameras, unchanged CenterPoint samples, train / resume / predict / init for BEVFusion and
BEVFusion-C, checkpoints of the wrong kind, and the command line's option checks."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cm3d_pipeline.boxes import BOX_SCHEMA
from cm3d_pipeline.commands import cli
from cm3d_pipeline.synth import faults
from cm3d_pipeline.synth.world import instance_of_track
from cm3d_pipeline.training.augment import augment_frame, augment_frame_with_matrix
from cm3d_pipeline.training.camera_config import CameraConfig, load_camera_preset
from cm3d_pipeline.training.camera_data import (
    IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, CameraData, CameraFrame, collate_cameras, crop_and_flip, crop_offsets, pixel_scale,
    rotation_about_centre, warp_crop,
)
from cm3d_pipeline.training.checkpoint import initialise_from, read_checkpoint
from cm3d_pipeline.training.config import AugmentConfig, TrainingConfig, TrainingConfigError
from cm3d_pipeline.training.dataset import TrainingDataset, collate
from cm3d_pipeline.training.errors import CheckpointError, TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, boxes_to_lidar
from cm3d_pipeline.training.fusion import build_model, forward_model
from cm3d_pipeline.training.image_backbone import ResNetBackbone
from cm3d_pipeline.training.predict import load_detector, predict_frames
from cm3d_pipeline.training.trainer import train_detector
from cm3d_pipeline.training.training_set import build_training_set
from tests.training._data import tiny

# the world the geometry test augments: every BEV transform on, images resized, cropped and flipped
BEV_AUG = {"augment.rotate_rad": 0.6, "augment.flip_x": True, "augment.flip_y": True, "augment.scale_range": [0.9, 1.1],
           "augment.translate_std_m": 0.5, "augment.copy_paste": False}
IMAGE_AUG = {"image_size": [128, 320], "augment_resize_range": [0.8, 1.25], "augment_flip": True, "augment_rotate_deg": [-15.0, 15.0]}
# the trained runs: a quarter of the tiny preset's area, 4 frames, batch 2, one epoch
SMALL = {"grid.point_range_m": [-25.6, -25.6, -5.0, 25.6, 25.6, 3.0], "optim.batch_size": 2, "optim.epochs": 1,
         "augment.copy_paste": False}
FRAMES = [FrameRef("synth-0000", 0), FrameRef("synth-0000", 1), FrameRef("synth-0001", 0), FrameRef("synth-0001", 1)]


def _centre_hits(reader: FrameReader, cameras: CameraData, ref: FrameRef, config: TrainingConfig, seed: int | None,
                 forget: str | None = None) -> tuple[dict[tuple[str, int], tuple[bool, bool]], CameraFrame]:
    """Per (camera, box index): is the box centre inside the network image, and does it land on a pixel of
    the box's own instance in the instance image moved by the same pixel map (nearest)?

    seed None: no augmentation; else the BEV and image augmentation drawn from default_rng(seed).
    forget "bev": project the moved boxes without undoing bev_aug; "image": with the test-time K."""
    log = reader.log(ref.scene)
    keyframe = log.keyframe(ref.frame)
    gt = keyframe.annotations
    boxes = boxes_to_lidar(gt, reader.pose(ref))
    ids = np.array([instance_of_track(t) for t in gt.column("track_id").to_pylist()])
    plain = cameras.frame(ref)
    if seed is None:
        bev, frame = np.eye(4), plain
    else:
        rng = np.random.default_rng(seed)
        _, boxes, bev = augment_frame_with_matrix(reader.points(ref), boxes, rng, config.augment)
        frame = cameras.frame(ref, rng, bev)
    H, W = cameras.config.image_size
    out = {}
    for i, name in enumerate(cameras.cameras(ref.scene)):
        instances = cv2.warpAffine(log.decode_instances(keyframe, name), frame.image_aug[i][:2], (W, H),
                                   flags=cv2.INTER_NEAREST, borderValue=0)
        K = (plain if forget == "image" else frame).intrinsics[i].double().numpy()
        T = frame.T_lidar_from_camera[i].double().numpy()
        camera_from_lidar = np.linalg.inv(T if forget == "bev" else bev @ T)
        centres = np.c_[boxes[:, :3], np.ones(len(boxes))] @ camera_from_lidar.T
        uvw = centres[:, :3] @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = np.rint(uvw[:, 0] / uvw[:, 2]), np.rint(uvw[:, 1] / uvw[:, 2])
        for k in range(len(boxes)):
            inside = bool(centres[k, 2] > 1.0 and 0 <= u[k] < W and 0 <= v[k] < H)
            out[(name, k)] = (inside, inside and bool(instances[int(v[k]), int(u[k])] == ids[k]))
    return out, frame


def test_box_centres_land_on_their_instance_after_image_and_bev_augmentation(train_root: Path) -> None:
    config = tiny(**BEV_AUG)
    reader = FrameReader(train_root / "logs", config.data)
    cameras = CameraData(reader, load_camera_preset("tiny").with_overrides(**IMAGE_AUG))
    flipped = 0
    for ref in (FrameRef("synth-0000", 0), FrameRef("synth-0001", 2)):
        plain, _ = _centre_hits(reader, cameras, ref, config, None)
        # un-augmented: the boxes whose centre shows (not hidden behind another object or a facade)
        seen = {k for k, (_, hit) in plain.items() if hit}
        assert len(seen) >= 15
        for seed in (0, 1, 2):
            augmented, frame = _centre_hits(reader, cameras, ref, config, seed)
            flipped += int((frame.image_aug[:, 0, 0] < 0).sum())
            kept = [k for k in seen if augmented[k][0]]  # still inside the resized, cropped image
            assert len(kept) >= 0.6 * len(seen)
            hits = sum(augmented[k][1] for k in kept)
            assert hits >= 0.95 * len(kept), (ref, seed, hits, len(kept))
            # the check can fail: leave out either half of the augmentation and few centres land
            for forget in ("bev", "image"):
                wrong, _ = _centre_hits(reader, cameras, ref, config, seed, forget)
                assert sum(wrong[k][1] for k in seen) <= 0.4 * len(seen), (forget, seed)
    assert flipped >= 3  # some images were flipped, some not


def test_augmented_pixels_are_the_image_moved_by_its_pixel_map(train_root: Path) -> None:
    """Resize, crop, flip and rotation as drawn: the network image equals the fit-width image warped by
    image_aug (one bilinear warp), and not the same without the rotation, so K and pixels agree."""
    config = tiny()
    cameras = CameraData(FrameReader(train_root / "logs", config.data), load_camera_preset("tiny").with_overrides(**IMAGE_AUG))
    ref = FrameRef("synth-0000", 1)
    base = cameras.base_images(ref)
    H, W = cameras.config.image_size
    mean, std = np.array(IMAGENET_MEAN_RGB), np.array(IMAGENET_STD_RGB)
    errors, unrotated_errors, angles = [], [], []
    for seed in (0, 1):
        frame = cameras.frame(ref, np.random.default_rng(seed))
        pixels = (frame.images.numpy().transpose(0, 2, 3, 1) * std + mean) * 255.0
        for i, image in enumerate(base.images):
            to_network = frame.image_aug[i] @ np.linalg.inv(base.fit_width[i])
            angle = float(np.arctan2(to_network[1, 0], to_network[1, 1]))
            without = rotation_about_centre(-angle, (H, W)) @ to_network
            inside = cv2.erode(cv2.warpAffine(np.ones(image.shape[:2], np.uint8), to_network[:2], (W, H)), np.ones((5, 5), np.uint8)) > 0
            for A, out in ((to_network, errors), (without, unrotated_errors)):
                expected = cv2.warpAffine(image.astype(np.float64), A[:2], (W, H), flags=cv2.INTER_LINEAR)
                out.append(float(np.abs(pixels[i] - expected)[inside].mean()))
            angles.append(abs(np.rad2deg(angle)))
    assert max(angles) > 5.0 and max(angles) <= 15.0 + 1e-6
    big = [k for k, a in enumerate(angles) if a > 5.0]
    assert max(errors) < 3.0, errors  # two interpolations (resize, then warp) against one
    assert min(unrotated_errors[k] for k in big) > 2.0 * max(errors[k] for k in big), (errors, unrotated_errors)
    # the rotation is about the window's centre: that pixel stays put
    R = rotation_about_centre(0.3, (H, W))
    assert np.allclose(R @ [(W - 1) / 2, (H - 1) / 2, 1.0], [(W - 1) / 2, (H - 1) / 2, 1.0])


def test_pixel_maps_match_what_the_image_operations_do() -> None:
    # a resize: a horizontal and a vertical ramp land where pixel_scale says (pixel centres at integers)
    h, w = 45, 80
    ramp = np.stack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)), axis=-1)
    ramp = np.concatenate([ramp, np.zeros((h, w, 1), np.float32)], axis=-1)
    for size in ((30, 52), (22, 40), (57, 101), (90, 160)):
        out = warp_crop(ramp, size, 0, 0, False, size)
        A = pixel_scale(size[1] / w, size[0] / h)
        v, u = np.mgrid[2:size[0] - 2, 2:size[1] - 2]
        source = np.linalg.inv(A) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        # INTER_AREA's weights put a shrunk pixel up to 0.08 px off; without the half-pixel terms: 0.2-0.5 px
        assert np.abs(out[2:-2, 2:-2, 0].ravel() - source[0]).max() < 0.1
        assert np.abs(out[2:-2, 2:-2, 1].ravel() - source[1]).max() < 0.1
    # a crop (also past the border: black) and a flip move every pixel exactly where crop_and_flip says
    image = np.random.default_rng(0).integers(1, 255, (h, w, 3), dtype=np.uint8)
    for offset_u, offset_v, flip in ((7, 5, False), (-6, 10, True), (30, -4, True)):
        out = warp_crop(image, (h, w), offset_u, offset_v, flip, (40, 64))
        A = crop_and_flip(offset_u, offset_v, flip, 64)
        v, u = np.mgrid[0:h, 0:w]
        uv = (A @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))[:2].round().astype(int)
        inside = (uv[0] >= 0) & (uv[0] < 64) & (uv[1] >= 0) & (uv[1] < 40)
        assert np.array_equal(out[uv[1, inside], uv[0, inside]], image[v.ravel()[inside], u.ravel()[inside]])
        assert (out.reshape(-1, 3).min(axis=1) == 0).sum() == 40 * 64 - inside.sum()  # the rest is black
    # a test-time frame keeps the bottom rows, centred: 180 rows scaled to 320 wide, the bottom 128 kept
    assert crop_offsets((180, 320), (128, 320), None) == (0, 52)
    assert crop_offsets((170, 300), (128, 320), 0.0) == (-20, 42) and crop_offsets((170, 300), (128, 320), 0.999) == (0, 42)


def test_the_dataset_gives_the_camera_half_of_the_same_draws(train_root: Path) -> None:
    config = tiny(**BEV_AUG)
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    camera = load_camera_preset("tiny").with_overrides(**IMAGE_AUG)
    lidar_only = TrainingDataset(data.frames, data.targets, data.reader, config)
    cameras = CameraData(data.reader, camera, cache=True)
    fused = TrainingDataset(data.frames, data.targets, data.reader, config, camera=cameras)
    a, b = lidar_only[(2, 3)], fused[(2, 3)]
    assert a.camera is None and b.camera is not None
    assert torch.equal(a.points, b.points) and torch.equal(a.boxes, b.boxes)  # the camera draws come after the LiDAR's
    # what the dataset does by hand: the LiDAR draws, then the camera draws from the same generator
    ref = data.frames[2]
    rng = np.random.default_rng([config.optim.seed, 3, 2])
    _, _, bev = augment_frame_with_matrix(data.reader.points(ref), data.targets[ref].boxes, rng, config.augment)
    by_hand = CameraData(data.reader, camera).frame(ref, rng, bev)
    assert torch.equal(b.camera.images, by_hand.images) and torch.equal(b.camera.intrinsics, by_hand.intrinsics)
    assert torch.allclose(b.camera.bev_aug, torch.as_tensor(bev, dtype=torch.float32))
    assert torch.equal(fused[(2, 3)].camera.images, b.camera.images)  # from the cache: the same sample
    assert not torch.equal(fused[(2, 4)].camera.intrinsics, b.camera.intrinsics)  # another epoch, other draws
    # ImageNet-normalised RGB: a black pixel is -mean / std per channel
    images = b.camera.images
    assert images.shape == (6, 3, 128, 320) and images.dtype == torch.float32
    batch = collate([fused[(0, 0)], fused[(1, 0)]])
    assert batch.camera is not None and batch.camera.images.shape == (2, 6, 3, 128, 320)
    assert batch.camera.camera_mask.all() and batch.to("cpu").camera is not None


def test_a_keyframe_missing_a_camera_gets_a_zero_image_and_mask_false(train_root: Path, tmp_path: Path) -> None:
    src = train_root / "logs" / "synth-0000.mcap"

    def drop_back_camera(name: str, values: dict) -> dict:
        if name == "keyframes":
            frames = json.loads(values["keyframes"])
            frames[1]["cameras"]["CAM_BACK"] = None
            return {**values, "keyframes": json.dumps(frames)}
        return values

    faults.rewrite_log(src, tmp_path / "logs" / "synth-0000.mcap", metadata=drop_back_camera)
    config = tiny()
    reader = FrameReader(tmp_path / "logs", config.data)
    assert reader.log("synth-0000").info.keyframes[1].camera_timestamps_ns["CAM_BACK"] is None
    cameras = CameraData(reader, load_camera_preset("tiny"))
    order = cameras.cameras("synth-0000")
    back = order.index("CAM_BACK")
    whole, missing = cameras.frame(FrameRef("synth-0000", 0)), cameras.frame(FrameRef("synth-0000", 1), np.random.default_rng(0))
    assert whole.camera_mask.all() and whole.num_cameras == missing.num_cameras == len(order) == 6
    assert missing.camera_mask.tolist() == [i != back for i in range(6)]
    assert float(missing.images[back].abs().sum()) == 0.0 and float(missing.images[back - 1].abs().sum()) > 0
    assert torch.isfinite(missing.intrinsics).all() and torch.isfinite(missing.T_lidar_from_camera).all()
    # the models take the batch
    inputs = collate_cameras([whole, missing])
    assert inputs.camera_mask.sum() == 11
    for kind in ("bevfusion", "bevfusion-c"):
        model = build_model(kind, config, load_camera_preset("tiny"), seed=0).eval()
        with torch.no_grad():
            out = forward_model(model, kind, torch.zeros(0, 5), torch.zeros(0, dtype=torch.long), 2, inputs)
        assert all(torch.isfinite(t.heatmap).all() for t in out.tasks)


def test_a_camera_model_on_logs_without_cameras_fails_before_training(train_root: Path, tmp_path: Path) -> None:
    for scene in ("synth-0000", "synth-0001"):
        faults.strip_cameras(train_root / "logs" / f"{scene}.mcap", tmp_path / "logs" / f"{scene}.mcap")
    config = tiny(**SMALL)
    data = build_training_set(tmp_path / "logs", train_root / "labels", "ground_truth_boxes", config, frames=FRAMES[:2])
    with pytest.raises(TrainingDataError, match=r"scene synth-0000 \(.*synth-0000\.mcap\) has no cameras: a bevfusion model"):
        train_detector(config, data, tmp_path / "run", model="bevfusion", camera=load_camera_preset("tiny"))
    with pytest.raises(TrainingConfigError, match="copy-paste"):
        train_detector(tiny(**{**SMALL, "augment.copy_paste": True}), data, tmp_path / "run", model="bevfusion-c",
                       camera=load_camera_preset("tiny"))
    with pytest.raises(TrainingConfigError, match="needs a camera config"):
        train_detector(config, data, tmp_path / "run", model="bevfusion")
    assert not (tmp_path / "run").exists()


def test_centerpoint_samples_are_unchanged(train_root: Path) -> None:
    config = tiny(**{"augment.rotate_rad": 0.5, "augment.flip_x": True, "augment.flip_y": True, "augment.copy_paste": False})
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config)
    dataset = TrainingDataset(data.frames, data.targets, data.reader, config)
    h = hashlib.sha256()
    for item in [(0, 0), (3, 2), (5, 7)]:
        s = dataset[item]
        assert s.camera is None
        for t in [s.points, s.boxes, s.labels] + [x for task in s.targets for x in (task.heatmap, task.box, task.index, task.mask)]:
            a = t.numpy()
            h.update(np.round(a, 4).tobytes() if a.dtype.kind == "f" else a.tobytes())
    # history: computed with the code before camera training (commit 1e90711) and after it: the same
    assert h.hexdigest() == "b24531632c62a1fc25688cc56c764ab9560d411f25e299091502efc0ec63e700"
    # augment_frame is augment_frame_with_matrix without the matrix, bit for bit; the matrix moves the points
    ref = data.frames[1]
    points, boxes = data.reader.points(ref), data.targets[ref].boxes
    for seed in range(3):
        p, b = augment_frame(points, boxes, np.random.default_rng(seed), AugmentConfig())
        q, c, M = augment_frame_with_matrix(points, boxes, np.random.default_rng(seed), AugmentConfig())
        assert np.array_equal(p, q) and np.array_equal(b, c)
        moved = points[:, :3].astype(np.float64) @ M[:3, :3].T + M[:3, 3]
        assert np.allclose(moved, q[:, :3], atol=1e-3) and np.allclose(boxes[:, :3] @ M[:3, :3].T + M[:3, 3], c[:, :3], atol=1e-3)


@pytest.fixture(scope="module")
def runs(train_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One-epoch runs on 4 frames: a CenterPoint, a BEVFusion and a BEVFusion-C (tiny camera preset)."""
    out = tmp_path_factory.mktemp("camera_runs")
    config = tiny(**SMALL)
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config, frames=FRAMES)
    camera = load_camera_preset("tiny")
    paths = {}
    for kind in ("centerpoint", "bevfusion", "bevfusion-c"):
        result = train_detector(config, data, out / kind, model=kind, camera=None if kind == "centerpoint" else camera)
        paths[kind] = result.checkpoint
    return paths


@pytest.mark.parametrize("kind", ["bevfusion", "bevfusion-c"])
def test_camera_models_train_resume_and_predict(train_root: Path, runs: dict[str, Path], tmp_path: Path, kind: str) -> None:
    config, camera = tiny(**SMALL), load_camera_preset("tiny")
    doc = read_checkpoint(runs[kind])
    assert doc["model_kind"] == kind and CameraConfig.from_dict(doc["camera_config"]) == camera and doc["epoch"] == 1
    summary = json.loads((runs[kind].parent / "train.json").read_text())
    assert summary["model"] == kind and summary["camera_config"]["preset"] == "tiny" and summary["finished"]
    assert np.isfinite(summary["epochs"][0]["loss"]) and summary["epochs"][0]["steps"] == 2
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config, frames=FRAMES)
    again = train_detector(config, data, runs[kind].parent, model=kind, camera=camera)  # this run: resumed, nothing to do
    assert again.resumed_from_epoch == 1 and len(again.history) == 1
    other = "bevfusion-c" if kind == "bevfusion" else "bevfusion"
    with pytest.raises(CheckpointError, match=f"holds another run \\(it holds a {kind} model, not a {other}\\)"):
        train_detector(config, data, runs[kind].parent, model=other, camera=camera)
    with pytest.raises(CheckpointError, match=r"its camera config differs"):
        train_detector(config, data, runs[kind].parent, model=kind, camera=camera.with_overrides(augment_flip=True))
    # deterministic: the same run elsewhere gives the same weights
    twin = train_detector(config, data, tmp_path / "twin", model=kind, camera=camera)
    a, b = doc["model"], read_checkpoint(twin.checkpoint)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)

    detector = load_detector(runs[kind])
    assert detector.kind == kind and detector.camera_config == camera and detector.uses_camera
    tables = predict_frames(detector, data.reader, FRAMES[:2], batch_size=2)
    assert list(tables) == FRAMES[:2]
    for table in tables.values():
        assert table.schema.names == BOX_SCHEMA.names
        assert set(table.column("source").to_pylist()) <= {kind}


def test_a_checkpoint_of_another_kind_is_refused_naming_both(runs: dict[str, Path]) -> None:
    for path, expected, held in ((runs["bevfusion"], "centerpoint", "bevfusion"), (runs["centerpoint"], "bevfusion", "centerpoint"),
                                 (runs["bevfusion-c"], "bevfusion", "bevfusion-c")):
        with pytest.raises(CheckpointError) as info:
            load_detector(path, model=expected)
        message = str(info.value)
        assert str(path) in message and f"holds a {held} model, not the {expected} model" in message
        assert len(message.splitlines()) == 1
    assert load_detector(runs["centerpoint"], model="centerpoint").kind == "centerpoint"


def test_init_from_a_centerpoint_reports_loaded_and_reinitialised_layers(train_root: Path, runs: dict[str, Path],
                                                                        tmp_path: Path) -> None:
    config = tiny(**SMALL)
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config, frames=FRAMES[:2])
    # a fuser wider than the pillar features: the backbone's first conv cannot be loaded
    camera = load_camera_preset("tiny").with_overrides(fuser_channels=48)
    result = train_detector(config, data, tmp_path / "init", model="bevfusion", camera=camera, init=runs["centerpoint"])
    report = json.loads(result.summary.read_text())["init"]
    assert report["model"] == "bevfusion" and report["source_model"] == "centerpoint"
    assert any(n.startswith("encoder.") for n in report["loaded_layers"])
    assert any(n.startswith("head.tasks.0.") for n in report["loaded_layers"])
    assert "backbone.blocks.0.0" in report["reinitialised_layers"]
    assert any(n.startswith("camera.backbone.") for n in report["reinitialised_layers"])
    assert any(n.startswith("fuser.") for n in report["reinitialised_layers"])
    assert not any(n.startswith(("encoder.", "head.", "neck.")) for n in report["reinitialised_layers"])
    source = read_checkpoint(runs["centerpoint"])["model"]
    built = build_model("bevfusion", config, camera, seed=0)
    initialise_from(built, runs["centerpoint"], config)
    state = built.state_dict()
    encoder = [k for k in source if k.startswith("encoder.")]
    assert encoder and all(torch.equal(state[k], source[k]) for k in encoder)


def _train_args(root: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--logs", str(root / "logs"), "--labels", str(root / "labels"), "--targets", "ground_truth_boxes",
            "--preset", "tiny", "--out", str(out), *extra]


def test_cli_refuses_bad_combinations_naming_the_option(train_root: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    cases = [(["--model", "bevfusion", "--copy-paste", "on"], "--copy-paste"),
             (["--camera-preset", "tiny"], "--camera-preset"),
             (["--set", "camera.image_size=[64,176]"], "--set camera.image_size"),
             (["--model", "bevfusion-c", "--nproc", "2"], "--nproc"),
             (["--image-backbone-weights", str(tmp_path / "resnet.pt")], "--image-backbone-weights"),
             (["--model", "bevfusion", "--image-backbone-weights", str(tmp_path / "resnet.pt")], str(tmp_path / "resnet.pt"))]
    for extra, option in cases:
        assert cli.main(_train_args(train_root, out, *extra)) == 2
        err = capsys.readouterr().err.strip()
        assert option in err and len(err.splitlines()) == 1, err
    with pytest.raises(SystemExit):
        cli.main(_train_args(train_root, out, "--model", "pointpillars"))
    assert "invalid choice: 'pointpillars'" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(TrainingConfigError, match="camera.augment_resize_range"):
        load_camera_preset("tiny").with_overrides(augment_resize_range=[1.2, 0.8])


def test_image_backbone_weights_start_the_backbone_and_are_recorded(train_root: Path, tmp_path: Path) -> None:
    config = tiny(**SMALL)
    data = build_training_set(train_root / "logs", train_root / "labels", "ground_truth_boxes", config, frames=FRAMES[:2])
    camera = load_camera_preset("tiny")
    torch.manual_seed(123)
    weights = ResNetBackbone(camera.backbone_channels, camera.backbone_blocks, 0.1).state_dict()
    path = tmp_path / "resnet.pt"
    torch.save(weights, path)
    result = train_detector(config, data, tmp_path / "run", model="bevfusion-c", camera=camera.with_overrides(backbone_weights=str(path)))
    trained = read_checkpoint(result.checkpoint)["model"]
    random = build_model("bevfusion-c", config, camera, seed=config.optim.seed).state_dict()
    convs = [k for k, v in weights.items() if v.ndim == 4]
    assert convs
    for key in convs:  # one step of training moves a weight by about the lr; the random init is far off
        moved = float((trained[f"camera.backbone.{key}"] - weights[key]).abs().max())
        assert moved < 0.01 < float((random[f"camera.backbone.{key}"] - weights[key]).abs().max()), key
    recorded = json.loads(result.summary.read_text())["image_backbone_weights"]
    assert recorded == {"path": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    wrong = tmp_path / "wrong.pt"  # another backbone's sizes: refused before training, naming the file and key
    torch.save(ResNetBackbone((8, 16), (1, 1), 0.1).state_dict(), wrong)
    with pytest.raises(CheckpointError, match=r"wrong\.pt.*does not fit the image backbone"):
        train_detector(config, data, tmp_path / "wrong", model="bevfusion-c", camera=camera.with_overrides(backbone_weights=str(wrong)))
    assert not (tmp_path / "wrong" / "checkpoint.pt").exists()


def test_cli_trains_and_predicts_a_camera_model(train_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frames = tmp_path / "frames.json"
    frames.write_text(json.dumps({"synth-0000": [0, 1]}))
    run = tmp_path / "run"
    assert cli.main(_train_args(train_root, run, "--model", "bevfusion-c", "--frames", str(frames), "--epochs", "1",
                                "--set", "grid.point_range_m=[-25.6,-25.6,-5,25.6,25.6,3]",
                                "--set", "camera.image_size=[32,88]")) == 0
    summary = json.loads((run / "train.json").read_text())
    assert summary["model"] == "bevfusion-c" and summary["camera_config"]["image_size"] == [32, 88]
    assert summary["config"]["augment"]["copy_paste"] is False  # auto: off for camera models although the targets are ground truth
    pred = tmp_path / "pred.json"
    assert cli.main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--logs", str(train_root / "logs"),
                     "--scenes", "synth-0000", "--out", str(pred)]) == 0
    doc = json.loads(pred.read_text())
    assert doc["meta"]["use_camera"] is True and doc["meta"]["use_lidar"] is False and len(doc["results"]) == 3
    assert "bevfusion-c" in capsys.readouterr().out
