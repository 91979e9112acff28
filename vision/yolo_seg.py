"""YOLOv8-seg inference with onnxruntime only (no torch on the rover).

The model is an Ultralytics-format export: input ``[1, 3, H, W]`` (RGB, 0..1), output0
``[1, 4 + nc + 32, N]`` (box cx, cy, w, h in input pixels, class scores, 32 mask
coefficients) and output1 ``[1, 32, H/4, W/4]`` (mask prototypes). The input size is read
from the model. Masks are sigmoid(coefficients @ prototypes) cropped to a *padded* box: a
thin diagonal crack runs along the box diagonal and plain box cropping clips its ends.
Scores are calibrated and the mask threshold set by the model's decode settings, when it
has them (vision.detector_calibration).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.errors import ModelError, VisionError
from vision.detector_calibration import load_decode_settings
from vision.photometric import PhotometricParams, normalize
from vision.model_files import resolve_model

LETTERBOX_FILL = 114  # Ultralytics' padding grey; the model was trained with it


@dataclass
class Instance:
    """One detected crack instance in the pixel frame of the image it was found in."""
    box: tuple[int, int, int, int]   # x0, y0, x1, y1 (exclusive), image pixels
    mask: np.ndarray                 # bool, shape (y1 - y0, x1 - x0)
    confidence: float
    class_id: int = 0
    # the model's mask probability over the box (float32, same shape as mask), when asked for:
    # the refinement trusts confident pixels and decides the unsure ones from the image
    probability: np.ndarray | None = None

    @property
    def area_px(self) -> int:
        return int(self.mask.sum())

    def paint(self, canvas: np.ndarray, value: int = 255) -> None:
        x0, y0, x1, y1 = self.box
        canvas[y0:y1, x0:x1][self.mask] = value


def instances_to_mask(instances: list[Instance], shape: tuple[int, int]) -> np.ndarray:
    """Union of instance masks as a 0/255 uint8 image."""
    out = np.zeros(shape, np.uint8)
    for inst in instances:
        inst.paint(out)
    return out


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression; returns kept indices, best first."""
    order = np.argsort(-scores)
    x0, y0, x1, y1 = boxes_xyxy.T
    areas = np.maximum(x1 - x0, 0) * np.maximum(y1 - y0, 0)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        iw = np.maximum(0, np.minimum(x1[i], x1[rest]) - np.maximum(x0[i], x0[rest]))
        ih = np.maximum(0, np.minimum(y1[i], y1[rest]) - np.maximum(y0[i], y0[rest]))
        inter = iw * ih
        iou = inter / np.maximum(areas[i] + areas[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.array(keep, dtype=np.int64)


def input_blob(letterboxed_bgr: np.ndarray, byte_input: bool = False) -> np.ndarray:
    """The model input of a letterboxed BGR photo: 1 x 3 x H x W RGB, float 0-1 (or its uint8
    bytes for a model that takes them)."""
    blob = letterboxed_bgr[:, :, ::-1].transpose(2, 0, 1)[None]
    return np.ascontiguousarray(blob if byte_input else blob.astype(np.float32) / 255.0)


class YoloSegModel:
    """A loaded crack segmentation model. ``predict(image_bgr)`` -> list of Instance."""

    def __init__(self, path: str | Path, confidence: float = 0.3, iou: float = 0.5,
                 mask_threshold: float | None = None, box_pad_frac: float = 0.1, box_pad_px: int = 8,
                 threads: int = 1, max_instances: int = 100, calibrated: bool = True,
                 keep_probability: bool = False, photometric: PhotometricParams | None = None):
        """``confidence`` floors the calibrated score when the model has decode settings
        (vision.detector_calibration), else the raw one; ``mask_threshold`` None = the model's
        own (else 0.5); ``calibrated=False`` ignores the settings (to fit new ones);
        ``keep_probability`` fills each Instance's ``probability`` (for the offline refinement);
        ``photometric``: the input normalisation's targets (vision.photometric), None = the decode
        settings' own (none without settings)."""
        self.keep_probability = keep_probability
        self.path = resolve_model(path)      # 'package:NAME' = a model shipped in the package
        self.confidence = confidence
        self.iou = iou
        self.box_pad_frac = box_pad_frac
        self.box_pad_px = box_pad_px
        self.max_instances = max_instances
        self.decode = load_decode_settings(self.path) if calibrated else None
        if photometric is None and self.decode is not None and self.decode.photometric is not None:
            photometric = PhotometricParams.from_dict(self.decode.photometric)
        self.photometric = photometric
        if mask_threshold is None:
            mask_threshold = self.decode.mask_threshold if self.decode else 0.5
        self.mask_threshold = mask_threshold
        try:
            import onnxruntime as ort
            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
            so.log_severity_level = 3
            self._session = ort.InferenceSession(str(self.path), sess_options=so,
                                                 providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own types for corrupt files
            raise ModelError(f"detector model {self.path} is unreadable: {e}") from e
        self._check_signature()

    def _check_signature(self) -> None:
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 2:
            raise ModelError(f"{self.path}: expected 1 input and 2 outputs (YOLOv8-seg), "
                             f"got {len(inputs)} and {len(outputs)}")
        shape = inputs[0].shape
        if len(shape) != 4 or shape[1] != 3 or not all(isinstance(d, int) for d in shape[2:]):
            raise ModelError(f"{self.path}: input shape {shape} is not [1, 3, H, W] with a fixed size")
        self.input_name = inputs[0].name
        # an INT8 model may take the photo's bytes (tools.quantize_detector --byte-input)
        self.byte_input = inputs[0].type == "tensor(uint8)"
        if not self.byte_input and inputs[0].type != "tensor(float)":
            raise ModelError(f"{self.path}: input type {inputs[0].type} is neither float nor uint8")
        self.input_h, self.input_w = int(shape[2]), int(shape[3])
        # run once: dimensions of exported graphs can be symbolic, actual arrays are not
        out0, out1 = self._run(np.full((self.input_h, self.input_w, 3), LETTERBOX_FILL, np.uint8))
        if out1.ndim != 4 or out1.shape[1] != 32 or out0.ndim != 3 or out0.shape[1] < 4 + 1 + 32:
            raise ModelError(f"{self.path}: outputs {out0.shape} / {out1.shape} are not YOLOv8-seg "
                             f"([1, 4+nc+32, N] and [1, 32, H/4, W/4])")
        self.num_classes = out0.shape[1] - 4 - 32
        self.proto_h, self.proto_w = out1.shape[2:]

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the model input."""
        return self.input_w, self.input_h

    def close(self) -> None:
        self._session = None

    def __enter__(self) -> "YoloSegModel":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self, letterboxed_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._session is None:
            raise VisionError("detector model is closed")
        out0, out1 = self._session.run(None, {self.input_name: input_blob(letterboxed_bgr, self.byte_input)})
        return out0, out1

    def letterbox(self, image_bgr: np.ndarray) -> tuple[np.ndarray, float, int, int]:
        """Resize keeping the aspect ratio and pad to the input size; returns (img, scale, pad_x, pad_y)."""
        h, w = image_bgr.shape[:2]
        scale = min(self.input_h / h, self.input_w / w)
        nw, nh = int(round(w * scale)), int(round(h * scale))
        resized = image_bgr if (nw, nh) == (w, h) else cv2.resize(image_bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
        pad_x, pad_y = (self.input_w - nw) // 2, (self.input_h - nh) // 2
        out = np.full((self.input_h, self.input_w, 3), LETTERBOX_FILL, np.uint8)
        out[pad_y:pad_y + nh, pad_x:pad_x + nw] = resized
        return out, scale, pad_x, pad_y

    def model_input(self, image_bgr: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, float, int, int]:
        """What the network sees of a photo: normalised (``photometric``) and letterboxed;
        (img, scale, pad_x, pad_y) as :meth:`letterbox`. The INT8 calibration feeds the same."""
        if self.photometric is not None:     # this camera's colour and exposure -> the training photos'
            image_bgr = normalize(image_bgr, self.photometric, valid)
        return self.letterbox(image_bgr)

    def predict(self, image_bgr: np.ndarray, valid: np.ndarray | None = None) -> list[Instance]:
        """Instances in ``image_bgr``; ``valid``: its road pixels (the rest is no-data fill), for
        the input normalisation's statistics."""
        if image_bgr is None or image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise VisionError(f"expected an H x W x 3 uint8 BGR image, got "
                              f"{None if image_bgr is None else (image_bgr.shape, image_bgr.dtype)}")
        h, w = image_bgr.shape[:2]
        lb, scale, pad_x, pad_y = self.model_input(image_bgr, valid)
        out0, out1 = self._run(lb)
        pred = out0[0].T                                 # (N, 4 + nc + 32)
        scores_all = pred[:, 4:4 + self.num_classes]
        class_ids = scores_all.argmax(axis=1)
        scores = scores_all[np.arange(len(pred)), class_ids]
        if self.decode is not None:
            scores = self.decode.calibrate(scores)
        sel = scores >= self.confidence
        if not sel.any():
            return []
        pred, scores, class_ids = pred[sel], scores[sel], class_ids[sel]
        cx, cy, bw, bh = pred[:, :4].T
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        keep = nms(boxes, scores, self.iou)[: self.max_instances]
        boxes, scores, class_ids = boxes[keep], scores[keep], class_ids[keep]
        coeffs = pred[keep, 4 + self.num_classes:]
        protos = out1[0].reshape(32, -1)
        logits = (coeffs @ protos).reshape(-1, self.proto_h, self.proto_w)

        # input-pixel boxes -> original-image boxes, padded so thin diagonal cracks keep their ends
        boxes_img = (boxes - np.array([pad_x, pad_y, pad_x, pad_y])) / scale
        instances = []
        for logit, box, score, cid in zip(logits, boxes_img, scores, class_ids):
            pad = self.box_pad_px + self.box_pad_frac * max(box[2] - box[0], box[3] - box[1])
            x0 = int(np.clip(np.floor(box[0] - pad), 0, w)); x1 = int(np.clip(np.ceil(box[2] + pad), 0, w))
            y0 = int(np.clip(np.floor(box[1] - pad), 0, h)); y1 = int(np.clip(np.ceil(box[3] + pad), 0, h))
            if x1 <= x0 or y1 <= y0:
                continue
            sampled = self._crop_logit(logit, (x0, y0, x1, y1), scale, pad_x, pad_y)
            # sigmoid(x) > t  <=>  x > logit(t)
            t = self.mask_threshold
            mask = sampled > np.log(t / (1.0 - t))
            if mask.any():
                prob = (1.0 / (1.0 + np.exp(-np.clip(sampled, -30, 30)))).astype(np.float32) if self.keep_probability else None
                instances.append(Instance((x0, y0, x1, y1), mask, float(score), int(cid), prob))
        return instances

    def _crop_logit(self, logit: np.ndarray, box: tuple[int, int, int, int], scale: float,
                    pad_x: int, pad_y: int) -> np.ndarray:
        """Sample the prototype-resolution logit map bilinearly at the pixels of an image box."""
        x0, y0, x1, y1 = box
        # image pixel centre -> input pixel -> prototype pixel (centres aligned)
        sx = self.proto_w / self.input_w
        sy = self.proto_h / self.input_h
        us = ((np.arange(x0, x1) + 0.5) * scale + pad_x) * sx - 0.5
        vs = ((np.arange(y0, y1) + 0.5) * scale + pad_y) * sy - 0.5
        map_x = np.broadcast_to(us[None, :], (y1 - y0, x1 - x0)).astype(np.float32)
        map_y = np.broadcast_to(vs[:, None], (y1 - y0, x1 - x0)).astype(np.float32)
        return cv2.remap(logit.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
