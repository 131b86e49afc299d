"""The `sam` segmenter: transformers SamModel prompted with boxes (the `transformers` extra).

The image is encoded once; all its boxes are decoded in chunks of `boxes_per_batch` with
single-mask output, and the low-resolution masks are upsampled to the stored image size by the
processor (threshold at logit 0). Sam2Model is not wired: its processor API differs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.labeling.detectors.hf_loading import load_pretrained, require_transformers, resolve_device, resolve_weights
from cm3d_pipeline.labeling.segmenters.base import SegmenterBackend


class SamSegmenter(SegmenterBackend):
    """SAM from a local weights directory (or a hub id with internet).

    Args:
        weights: directory with config.json, model.safetensors and (pre)processor_config.json.
        device: "auto" (cuda when present), "cpu", "cuda", ...
        boxes_per_batch: boxes decoded per forward of the mask decoder.
    """

    name = "sam"

    def __init__(self, weights: str, *, device: str = "auto", boxes_per_batch: int = 64) -> None:
        transformers = require_transformers("the sam segmenter backend")
        source, local_only = resolve_weights(self.name, weights)
        self.device = resolve_device(device)
        self.boxes_per_batch = max(1, int(boxes_per_batch))
        self.processor = transformers.SamProcessor.from_pretrained(source, local_files_only=local_only)
        self.model = load_pretrained(transformers.SamModel, source, local_only, self.device)

    def segment(self, image: NDArray, boxes: NDArray) -> NDArray:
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
            embeddings = self.model.get_image_embeddings(inputs["pixel_values"].to(self.device))
            for start in range(0, len(boxes), self.boxes_per_batch):
                chunk = inputs["input_boxes"][:, start:start + self.boxes_per_batch]  # (1, n, 4)
                result = self.model(image_embeddings=embeddings, input_boxes=chunk.to(self.device), multimask_output=False)
                masks = self.processor.image_processor.post_process_masks(
                    result.pred_masks.cpu(), inputs["original_sizes"], inputs["reshaped_input_sizes"])[0]  # (n, 1, H, W)
                out[start:start + chunk.shape[1]] = masks[:, 0].numpy().astype(bool)
        return out
