"""Open-vocabulary detectors through transformers: GroundingDINO and OWLv2 (the `transformers` extra).

Both are prompted with every phrase of the synonym table (prompts.py); a box takes the phrase
with the highest score, the phrase maps back to its class, and the class-wise NMS of
ImageDetector then collapses boxes of synonyms on one object ("sedan" and "car"). Scores are the
raw sigmoid probabilities.

Batching: ImageDetector.detect gets whatever views the caller batches (detect_keyframes sends
`batch_size` images, so batch_size=12 is two 6-camera keyframes per call), and `_detect_images`
runs one forward per image size over all of them. On CUDA the forward runs under bf16 (fp16 on
cards without bf16) autocast; logits and boxes are cast to float32 before the sigmoid, so
thresholds, phrase choice and NMS work on float32 as on CPU, where no autocast is used.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.labeling.detectors.base import Detections, ImageDetector, blind_classes_of
from cm3d_pipeline.labeling.detectors.hf_loading import (inference_autocast, load_pretrained, require_transformers, resolve_device,
                                                         resolve_weights)
from cm3d_pipeline.labeling.detectors.prompts import PromptTable, load_prompt_table


def cxcywh_to_xyxy(boxes: NDArray, width: float, height: float) -> NDArray:
    """(N, 4) normalised centre-size boxes -> pixel [x1, y1, x2, y2] for a width x height frame."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    xy1, xy2 = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    return np.hstack([xy1, xy2]) * [width, height, width, height]


def _best_phrases(scores: NDArray, boxes_px: NDArray, table: PromptTable) -> Detections:
    """Detections from per-query phrase scores (Q, P) and pixel boxes (Q, 4)."""
    which = scores.argmax(axis=1)
    best = scores[np.arange(len(scores)), which]
    phrases = [table.phrases[i] for i in which]
    return Detections(boxes_px, tuple(table.class_of[p] for p in phrases), best.astype(np.float64), tuple(phrases))


class _TransformersDetector(ImageDetector):
    """Shared loading and batching; subclasses define the model classes and one forward pass."""

    model_class = ""
    processor_class = ""
    tokenizer_files: tuple[tuple[str, ...], ...] = ()

    def __init__(self, weights: str, *, prompts: PromptTable | None = None, device: str = "auto",
                 score_threshold: float = 0.10, nms_iou: float = 0.75, resize: tuple[int, int] | None = (1024, 576)) -> None:
        super().__init__(score_threshold=score_threshold, nms_iou=nms_iou, resize=resize)
        transformers = require_transformers(f"the {self.name} detector backend")
        source, local_only = resolve_weights(self.name, weights, self.tokenizer_files)
        self.device = resolve_device(device)
        self.prompts = prompts or load_prompt_table()
        self.blind_classes = blind_classes_of(self.prompts.classes)
        self.processor = getattr(transformers, self.processor_class).from_pretrained(source, local_files_only=local_only)
        self.model = load_pretrained(getattr(transformers, self.model_class), source, local_only, self.device)

    def _detect_images(self, images: list[NDArray]) -> list[Detections]:
        import torch

        out: list[Detections | None] = [None] * len(images)
        sizes = sorted({img.shape[:2] for img in images})
        for size in sizes:  # one forward per image size, so no padding moves the boxes
            idx = [i for i, img in enumerate(images) if img.shape[:2] == size]
            with torch.inference_mode():
                found = self._forward([np.ascontiguousarray(images[i][..., ::-1]) for i in idx], size)
            for i, dets in zip(idx, found):
                out[i] = dets
        return [d if d is not None else Detections.empty() for d in out]

    @abstractmethod
    def _forward(self, rgb: list[NDArray], size: tuple[int, int]) -> list[Detections]:
        """Detections of same-size RGB images (H, W = size) in their pixels, before threshold and NMS."""


class GroundingDinoDetector(_TransformersDetector):
    """GroundingDINO (transformers GroundingDinoForObjectDetection) prompted with "a . b . c ."."""

    name = "grounding-dino"
    model_class = "GroundingDinoForObjectDetection"
    processor_class = "GroundingDinoProcessor"
    tokenizer_files = (("tokenizer.json", "vocab.txt"),)

    def __init__(self, weights: str, **kwargs: Any) -> None:
        super().__init__(weights, **kwargs)
        self.text = self.prompts.grounding_dino_text()
        self.phrase_tokens = self._phrase_token_indices()

    def _phrase_token_indices(self) -> list[NDArray]:
        """Token positions of each phrase in the tokenised prompt text (from character offsets)."""
        enc = self.processor.tokenizer(self.text, return_offsets_mapping=True)
        offsets = np.asarray(enc["offset_mapping"]).reshape(-1, 2)
        spans, start = [], 0
        for phrase in self.prompts.phrases:
            s = self.text.index(phrase, start)
            spans.append((s, s + len(phrase)))
            start = s + len(phrase)
        out = []
        for s, e in spans:
            tokens = np.flatnonzero((offsets[:, 1] > offsets[:, 0]) & (offsets[:, 0] < e) & (offsets[:, 1] > s))
            out.append(tokens)
        return out

    def _forward(self, rgb: list[NDArray], size: tuple[int, int]) -> list[Detections]:
        inputs = self.processor(images=rgb, text=[self.text] * len(rgb), return_tensors="pt").to(self.device)
        with inference_autocast(self.device):
            outputs = self.model(**inputs)
        probs = outputs.logits.float().sigmoid().cpu().numpy()  # (B, Q, max_text_len)
        boxes = outputs.pred_boxes.float().cpu().numpy()  # (B, Q, 4) normalised cx, cy, w, h
        h, w = size
        result = []
        for b in range(len(rgb)):
            scores = np.stack([probs[b][:, t].max(axis=1) if len(t) else np.zeros(len(probs[b])) for t in self.phrase_tokens], axis=1)
            result.append(_best_phrases(scores, cxcywh_to_xyxy(boxes[b], w, h), self.prompts))
        return result


class Owlv2Detector(_TransformersDetector):
    """OWLv2 (transformers Owlv2ForObjectDetection), one text query per phrase.

    OWLv2 pads images to a square (bottom and right) before resizing, so its normalised boxes
    are relative to a max(H, W) square.
    """

    name = "owlv2"
    model_class = "Owlv2ForObjectDetection"
    processor_class = "Owlv2Processor"
    tokenizer_files = (("tokenizer.json", "vocab.json"),)

    def _forward(self, rgb: list[NDArray], size: tuple[int, int]) -> list[Detections]:
        max_len = int(self.model.config.text_config.max_position_embeddings)
        inputs = self.processor(text=[list(self.prompts.phrases)] * len(rgb), images=rgb, return_tensors="pt",
                                padding="max_length", truncation=True, max_length=max_len).to(self.device)
        with inference_autocast(self.device):
            outputs = self.model(**inputs)
        probs = outputs.logits.float().sigmoid().cpu().numpy()  # (B, patches, phrases)
        boxes = outputs.pred_boxes.float().cpu().numpy()  # (B, patches, 4) normalised to the padded square
        side = float(max(size))
        return [_best_phrases(probs[b], cxcywh_to_xyxy(boxes[b], side, side), self.prompts) for b in range(len(rgb))]
