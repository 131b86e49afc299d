"""Backends that need no pixels (oracle boxes, box masks) get views without decoded images:
the same labels as with decoding, sizes checked from the image headers."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cm3d_pipeline.errors import SensorLogError
from cm3d_pipeline.labeling.detectors import camera_views, detect_keyframes
from cm3d_pipeline.labeling.detectors.oracle import OracleDetector
from cm3d_pipeline.labeling.segmenters import BoxSegmenter, segment_frame_detections
from cm3d_pipeline.sensors import SceneLog
from cm3d_pipeline.sensors.image_header import has_end_marker, image_size
from cm3d_pipeline.synth import SynthConfig, generate_scene
from tests.tiny_logs import write_tiny_log


@pytest.mark.parametrize("ext,params", [(".jpg", []), (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]), (".png", [])])
@pytest.mark.parametrize("size", [(1600, 900), (7, 3), (640, 480)])
def test_header_size_matches_the_decoded_size(ext: str, params: list, size: tuple[int, int]) -> None:
    image = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    data = cv2.imencode(ext, image, params)[1].tobytes()
    assert image_size(data) == size


def test_unreadable_headers_give_none() -> None:
    jpeg = cv2.imencode(".jpg", np.zeros((9, 16, 3), np.uint8))[1].tobytes()
    for data in (b"", b"\xff\xd8 not a jpeg", jpeg[:20], b"GIF89a", b"\x89PNG\r\n\x1a\n" + b"\x00" * 4):
        assert image_size(data) is None, data[:12]


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_a_cut_off_image_has_no_end_marker(ext: str) -> None:
    data = cv2.imencode(ext, np.random.default_rng(1).integers(0, 255, (36, 64, 3), dtype=np.uint8))[1].tobytes()
    assert has_end_marker(data) and not has_end_marker(data[:-20]) and not has_end_marker(data[: len(data) // 2])
    assert has_end_marker(data + b"\x00" * 16) == (ext == ".jpg")  # zero padding after a JPEG's end marker is common
    assert not has_end_marker(b"GIF89a")


def test_a_header_that_disagrees_with_the_calibration_is_refused_without_decoding(tmp_path: Path) -> None:
    wrong = cv2.imencode(".jpg", np.zeros((100, 200, 3), np.uint8))[1].tobytes()  # the tiny camera is 160x90
    path = write_tiny_log(tmp_path / "wrong.mcap", image_bytes=wrong)
    with SceneLog(path) as log, pytest.raises(SensorLogError, match=r"wrong.mcap, topic /CAM_FRONT/image, .*image is 200x100 but the calibration says 160x90"):
        camera_views(log, 0, decode=False)
    broken = write_tiny_log(tmp_path / "broken.mcap", image_bytes=b"\xff\xd8 not a jpeg")
    with SceneLog(broken) as log, pytest.raises(SensorLogError, match=r"image \(jpeg, \d+ bytes\) cannot be decoded: no readable JPEG/PNG header"):
        camera_views(log, 0, decode=False)


def test_oracle_boxes_and_box_masks_never_decode_an_image_and_equal_the_decoded_path(tmp_path: Path,
                                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    path = generate_scene(tmp_path / "s.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180),
                          seed=5, name="pixfree")
    detector, segmenter = OracleDetector(noise=0.05, miss_rate=0.1, seed=3), BoxSegmenter()
    with SceneLog(path) as log:
        # the decoded path, forced by backends that say they need pixels
        monkeypatch.setattr(OracleDetector, "needs_pixels", True)
        monkeypatch.setattr(BoxSegmenter, "needs_pixels", True)
        want_dets = detect_keyframes(log, [0, 1], detector)
        want_masks = segment_frame_detections(log, 1, want_dets[1], segmenter)[0]
        monkeypatch.undo()

        def refuse(*args: object) -> None:
            raise AssertionError("decoded an image")

        monkeypatch.setattr(SceneLog, "decode_image", refuse)
        dets = detect_keyframes(log, [0, 1], detector)
        masks, images = segment_frame_detections(log, 1, dets[1], segmenter)
    assert want_dets[1].num_rows > 3 and all(dets[i].equals(want_dets[i]) for i in (0, 1))
    assert masks.equals(want_masks) and all(image is None for image, _ in images.values())
