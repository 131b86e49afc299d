"""The `sam` segmenter: transformers SamModel prompted with boxes or single points (the `transformers` extra).

Boxes (`segment`, the 2D stage): the image is encoded once; all its boxes are decoded in chunks of
`boxes_per_batch` with single-mask output, and the low-resolution masks are upsampled to the stored
image size by the processor (threshold at logit 0).

Points (`segment_points`, the SAM3D BEV backend, METHOD.md section 2): the image is encoded once;
each point is one foreground prompt, decoded in chunks of `points_per_batch` with multimask output
(three candidates, as SAM's automatic mask generator); per point the candidate with the highest
predicted IoU is kept, upsampled to the image size, and scored with SAM's stability score.

Model calls run under `inference_autocast` (bf16/fp16 on CUDA, nothing on CPU); logits are cast
to float32 before any post-processing. Sam2Model is not wired: its processor API differs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.labeling.detectors.hf_loading import (inference_autocast, load_pretrained, require_transformers, resolve_device,
                                                         resolve_weights)
from cm3d_pipeline.labeling.segmenters.base import SegmenterBackend

# SAM's automatic mask generator: masks are logits > 0; stability compares thresholds 0 +- 1.
MASK_THRESHOLD = 0.0
STABILITY_OFFSET = 1.0


class SamSegmenter(SegmenterBackend):
    """SAM from a local weights directory (or a hub id with internet).

    Also a `bev.PointPromptSegmenter` (`segment_points`), the model of the SAM3D BEV backend.

    Args:
        weights: directory with config.json, model.safetensors and (pre)processor_config.json.
        device: "auto" (cuda when present), "cpu", "cuda", ...
        boxes_per_batch: boxes decoded per forward of the mask decoder (`segment`).
        points_per_batch: point prompts decoded per forward of the mask decoder (`segment_points`;
            SAM's automatic mask generator uses 64). Speed and memory only (results equal up to float rounding).
    """

    name = "sam"

    def __init__(self, weights: str, *, device: str = "auto", boxes_per_batch: int = 64, points_per_batch: int = 64) -> None:
        transformers = require_transformers("the sam segmenter backend")
        source, local_only = resolve_weights(self.name, weights)
        self.device = resolve_device(device)
        self.boxes_per_batch = max(1, int(boxes_per_batch))
        self.points_per_batch = max(1, int(points_per_batch))
        self.processor = transformers.SamProcessor.from_pretrained(source, local_files_only=local_only)
        self.model = load_pretrained(transformers.SamModel, source, local_only, self.device)

    def segment(self, image: NDArray, boxes: NDArray) -> NDArray:
        """Box-prompted masks; `image` is the stored (H, W, 3) uint8 **BGR** camera image (flipped to RGB here)."""
        import torch

        h, w = image.shape[:2]
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        out = np.zeros((len(boxes), h, w), dtype=bool)
        if not len(boxes):
            return out
        rgb = np.ascontiguousarray(image[..., ::-1])
        with torch.inference_mode():
            # One preprocessing of the image and all boxes (scaled to the model's input frame).
            inputs = self.processor(images=rgb, input_boxes=[boxes.tolist()], return_tensors="pt")
            with inference_autocast(self.device):
                embeddings = self.model.get_image_embeddings(inputs["pixel_values"].to(self.device))
            for start in range(0, len(boxes), self.boxes_per_batch):
                chunk = inputs["input_boxes"][:, start:start + self.boxes_per_batch]  # (1, n, 4)
                with inference_autocast(self.device):
                    result = self.model(image_embeddings=embeddings, input_boxes=chunk.to(self.device), multimask_output=False)
                masks = self.processor.image_processor.post_process_masks(
                    result.pred_masks.float().cpu(), inputs["original_sizes"], inputs["reshaped_input_sizes"])[0]  # (n, 1, H, W)
                out[start:start + chunk.shape[1]] = masks[:, 0].numpy().astype(bool)
        return out

    def segment_points(self, image_rgb: NDArray, points_px: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """One mask per single-point foreground prompt (the `bev.PointPromptSegmenter` interface).

        Unlike `segment` (stored BGR camera images), the image here is already **RGB** (the BEV
        rendering) and is passed to the processor as it is.

        Args:
            image_rgb: (H, W, 3) uint8 RGB.
            points_px: (P, 2) float pixel coordinates (column, row) of that image, one prompt each.

        Returns:
            masks (P, H, W) bool (upsampled logits > 0), predicted IoU (P,) float32 of the kept
            candidate (the best of SAM's three), stability (P,) float32 in [0, 1]: the IoU of the
            upsampled logits thresholded at +1 and at -1 (0 where even the -1 mask is empty).
        """
        import torch

        h, w = image_rgb.shape[:2]
        points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        masks = np.zeros((len(points), h, w), dtype=bool)
        iou, stability = np.zeros(len(points), np.float32), np.zeros(len(points), np.float32)
        if not len(points):
            return masks, iou, stability
        with torch.inference_mode():
            # One preprocessing of the image and all points: (1, P, 1, 2) in the model's input frame.
            inputs = self.processor(images=np.ascontiguousarray(image_rgb), input_points=[points[:, None, :].tolist()],
                                    return_tensors="pt")
            prompts = inputs["input_points"].to(self.device, torch.float32)
            labels = torch.ones(prompts.shape[:3], dtype=torch.int64, device=self.device)  # (1, P, 1): foreground
            with inference_autocast(self.device):
                embeddings = self.model.get_image_embeddings(inputs["pixel_values"].to(self.device))
            for start in range(0, len(points), self.points_per_batch):
                stop = min(start + self.points_per_batch, len(points))
                with inference_autocast(self.device):
                    result = self.model(image_embeddings=embeddings, input_points=prompts[:, start:stop],
                                        input_labels=labels[:, start:stop], multimask_output=True)
                scores = result.iou_scores[0].float()  # (n, 3)
                best = scores.argmax(1)
                rows = torch.arange(stop - start, device=best.device)
                low_res = result.pred_masks[0][rows, best].float()  # (n, h', w') logits of the best candidate
                logits = self.processor.image_processor.post_process_masks(
                    [low_res[:, None]], inputs["original_sizes"], inputs["reshaped_input_sizes"], binarize=False)[0][:, 0]
                strict = (logits > MASK_THRESHOLD + STABILITY_OFFSET).sum((1, 2), dtype=torch.int64)
                loose = (logits > MASK_THRESHOLD - STABILITY_OFFSET).sum((1, 2), dtype=torch.int64)
                masks[start:stop] = (logits > MASK_THRESHOLD).cpu().numpy()
                iou[start:stop] = scores[rows, best].cpu().numpy()
                stability[start:stop] = torch.where(loose > 0, strict / loose.clamp(min=1), 0.0).cpu().numpy()
        return masks, iou, stability
