"""INT8 detector for the Pi: static quantization with onnxruntime's own tools.

    python -m tools.quantize_detector --model vision/models/crack-yolov8n-seg.onnx \\
        --split models/split.json --out vision/models/crack-yolov8n-seg.int8.onnx [--keep-float decode]

onnxruntime.quantization.quantize_static, QDQ format, per-channel int8 weights and uint8
activations, calibrated on letterboxed TRAINING photos of every dataset of the split (never the
validation photos) with percentile activation ranges, after onnxruntime's pre-processing
(shape inference, graph optimisation).

``--keep-float`` says what stays in float: ``head`` the detection head's last layers (box, score
and mask-coefficient convolutions, the prototypes' last one) and the decode tail; ``tail`` the
decode tail only (the distribution-focal softmax included); ``decode`` only the box and score
arithmetic after the softmax (the score sigmoid, the anchor offsets and strides), so every
convolution, activation and the softmax run in INT8.

``--byte-input`` (default on): the INT8 model takes the letterboxed photo as uint8 bytes. The
input's quantize step is removed and its dequantize set to scale 1/255, zero point 0, which is
exactly the float model's ``pixel / 255``: no float conversion of the photo and one operator less.
vision.yolo_seg feeds bytes to any model whose input is uint8.

The float model's decode settings are re-tied to the new file (its sha256); re-fit them with
tools.calibrate_detector if the validation comparison (bench.bench_quant) says the masks moved.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from core.errors import ModelError, RoverError
from vision.datasplit import labelled_pairs, load_split
from vision.detector_calibration import file_sha256, load_decode_settings, save_decode_settings, settings_path
from vision.model_files import resolve_model
from vision.scoring import read_image
from vision.yolo_seg import YoloSegModel, input_blob

KEEP_FLOAT = ("head", "tail", "decode")


def training_photos(split_path: Path, count: int, seed: int = 0) -> list[Path]:
    """``count`` training photos drawn evenly from each dataset of the split (never validation)."""
    splits = load_split(split_path)
    rng = np.random.default_rng(seed)
    per = max(1, count // len(splits))
    photos = []
    for split in splits.values():
        pairs = labelled_pairs(split, "train")
        photos += [pairs[int(i)][0] for i in rng.choice(len(pairs), size=min(per, len(pairs)), replace=False)]
    return photos


def calibration_blobs(model: YoloSegModel, photos: list[Path]) -> list[np.ndarray]:
    """The photos as the float model's inputs (RGB, 0-1): normalised by its decode settings'
    photometric targets, when it has them, and letterboxed, as ``predict`` feeds them."""
    import cv2
    blobs = []
    for path in photos:
        blobs.append(input_blob(model.model_input(read_image(path, cv2.IMREAD_COLOR))[0]))
    return blobs


def float_nodes(model_path: Path, keep_float: str = "head") -> list[str]:
    """Names of the nodes left in float for ``keep_float`` (see the module doc)."""
    import onnx
    if keep_float not in KEEP_FLOAT:
        raise ModelError(f"keep_float must be one of {KEEP_FLOAT}, got {keep_float!r}")
    keep = []
    for node in onnx.load(str(model_path)).graph.node:
        name = node.name
        if "/model.22/" not in name:
            continue
        # Ultralytics names: /model.22/cv2.i/cv2.i.2/Conv (boxes), cv3 (scores), cv4 (mask
        # coefficients), /model.22/proto/cv3 (prototypes), /model.22/dfl (box decode)
        branch = any(part in name for part in ("/cv2.", "/cv3.", "/cv4.", "/proto/"))
        final_conv = any(f"/cv{k}.{i}.2/" in name for k in (2, 3, 4) for i in range(3)) or "/proto/cv3/" in name
        if keep_float == "head" and (final_conv or not branch):
            keep.append(name)
        elif keep_float == "tail" and not branch:
            keep.append(name)
        elif (keep_float == "decode" and not branch and "/dfl/" not in name
              and node.op_type not in ("Reshape", "Transpose") and name not in _HEAD_CONCATS):
            keep.append(name)    # the score sigmoid, slices, anchor offsets, strides, output concats
    return keep


# the three per-level concatenations of box and class channels feed the softmax: quantized with it
_HEAD_CONCATS = ("/model.22/Concat", "/model.22/Concat_1", "/model.22/Concat_2")


def take_bytes(model_path: Path) -> None:
    """Rewrite a QDQ model in place so that its input is the uint8 photo (see --byte-input)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    model = onnx.load(str(model_path))
    graph = model.graph
    name = graph.input[0].name
    quant = [n for n in graph.node if n.op_type == "QuantizeLinear" and n.input[0] == name]
    if len(quant) != 1 or any(n.input[0] == name for n in graph.node if n not in quant):
        raise ModelError(f"{model_path}: input {name!r} does not feed one QuantizeLinear only")
    q = quant[0]
    consumers = [n for n in graph.node if q.output[0] in n.input]
    if not consumers or any(n.op_type != "DequantizeLinear" for n in consumers):
        raise ModelError(f"{model_path}: the input's quantize step feeds more than dequantize steps")
    scale = numpy_helper.from_array(np.array(1.0 / 255.0, np.float32), f"{name}_byte_scale")
    zero = numpy_helper.from_array(np.array(0, np.uint8), f"{name}_byte_zero_point")
    graph.initializer.extend([scale, zero])
    for n in consumers:
        n.input[0], n.input[1] = name, scale.name
        if len(n.input) > 2:
            n.input[2] = zero.name
        else:
            n.input.append(zero.name)
    graph.node.remove(q)
    used = {i for n in graph.node for i in n.input}
    for init in [t for t in graph.initializer if t.name in q.input[1:] and t.name not in used]:
        graph.initializer.remove(init)
    dims = [d.dim_value for d in graph.input[0].type.tensor_type.shape.dim]
    graph.input[0].CopyFrom(helper.make_tensor_value_info(name, TensorProto.UINT8, dims))
    onnx.checker.check_model(model)
    onnx.save(model, str(model_path))


def quantize(model_path: Path, out: Path, photos: list[Path], keep_float: str = "head",
             byte_input: bool = True) -> Path:
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not photos:
        raise ModelError("no calibration photos")
    # with its decode settings, when it has them: the INT8 ranges are those of the normalised inputs
    float_model = YoloSegModel(model_path, calibrated=settings_path(resolve_model(model_path)).is_file())
    blobs = calibration_blobs(float_model, photos)
    input_name = float_model.input_name
    float_model.close()

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(blobs)

        def get_next(self):
            b = next(self._it, None)
            return None if b is None else {input_name: b}

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model_path), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                        calibrate_method=CalibrationMethod.Percentile,
                        nodes_to_exclude=float_nodes(pre, keep_float),
                        extra_options={"CalibPercentile": 99.99, "ActivationSymmetric": False})
    if byte_input:
        take_bytes(out)
    settings = load_decode_settings(model_path)
    if settings is not None:
        settings.model_sha256 = file_sha256(out)
        settings.fitted_on = dict(settings.fitted_on or {}, quantized_from=Path(model_path).name,
                                  keep_float=keep_float, byte_input=byte_input,
                                  note="float model's decode settings, re-tied to the INT8 file")
        save_decode_settings(out, settings)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.quantize_detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="float ONNX model (default: the shipped one)")
    ap.add_argument("--split", type=Path, default=Path("models/split.json"))
    ap.add_argument("--count", type=int, default=64, help="training photos used for calibration")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--keep-float", choices=KEEP_FLOAT, default="head", help="what stays in float (module doc)")
    ap.add_argument("--quantize-head", action="store_true", help="the same as --keep-float tail")
    ap.add_argument("--float-input", action="store_true", help="keep a float input (default: uint8 bytes)")
    a = ap.parse_args(argv)
    try:
        src = resolve_model(a.model)
        if a.out.resolve() == src.resolve():
            raise ModelError(f"{a.out}: would overwrite the float model")
        keep = "tail" if a.quantize_head else a.keep_float
        quantize(src, a.out, training_photos(a.split, a.count), keep, byte_input=not a.float_input)
        YoloSegModel(a.out).close()      # the result loads and passes the signature checks
    except RoverError as e:
        print(f"quantize_detector: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"model": str(a.out), "bytes": a.out.stat().st_size, "from": str(src),
                      "from_bytes": src.stat().st_size, "keep_float": keep, "byte_input": not a.float_input}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
