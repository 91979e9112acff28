"""tools.quantize_detector on the shipped model: a real onnxruntime static quantization
(calibrated here on two of tests/data/cfd's photos, to keep the test short), read back by
vision.yolo_seg with its uint8 input, and its masks against the float model's on another photo."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")

from core.errors import ModelError
from tools import quantize_detector as qd
from vision.model_files import resolve_model
from vision.yolo_seg import YoloSegModel, instances_to_mask

PHOTOS = sorted((Path(__file__).parent / "data" / "cfd" / "images").glob("*.jpg"))


@pytest.fixture(scope="module")
def int8_model(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("int8") / "model.int8.onnx"
    qd.quantize(resolve_model(None), out, PHOTOS[:2], keep_float="decode", byte_input=True)
    return out


def test_the_int8_model_takes_bytes_and_finds_the_float_models_cracks(int8_model):
    import onnxruntime as ort
    sess = ort.InferenceSession(str(int8_model), providers=["CPUExecutionProvider"])
    assert sess.get_inputs()[0].type == "tensor(uint8)"
    ops = {n.op_type for n in __import__("onnx").load(str(int8_model)).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    with YoloSegModel(resolve_model(None)) as fm, YoloSegModel(int8_model) as im:
        assert im.byte_input and not fm.byte_input
        for photo in PHOTOS[2:4]:
            img = cv2.imread(str(photo), cv2.IMREAD_COLOR)
            a = instances_to_mask(fm.predict(img), img.shape[:2]) > 0
            b = instances_to_mask(im.predict(img), img.shape[:2]) > 0
            assert a.sum() > 200, "the float model finds the photo's crack"
            iou = (a & b).sum() / max(1, (a | b).sum())
            assert iou > 0.5, f"{photo.name}: INT8 masks IoU {iou:.2f} with the float model's"


def test_decode_settings_follow_the_int8_file(int8_model):
    from vision.detector_calibration import file_sha256, load_decode_settings
    settings = load_decode_settings(int8_model)
    assert settings is not None and settings.model_sha256 == file_sha256(int8_model)
    assert settings.fitted_on["keep_float"] == "decode" and settings.fitted_on["byte_input"] is True


def test_what_stays_float():
    model = resolve_model(None)
    head, tail, decode = (set(qd.float_nodes(model, k)) for k in qd.KEEP_FLOAT)
    assert decode < tail < head
    assert "/model.22/dfl/Softmax" in tail and "/model.22/dfl/Softmax" not in decode
    assert "/model.22/Sigmoid" in decode          # the score stays float for the calibrated floor
    assert not any("/cv2." in n or "/proto/" in n for n in tail)
    with pytest.raises(ModelError, match="keep_float"):
        qd.float_nodes(model, "everything")


def test_a_model_without_a_quantized_input_is_refused_by_take_bytes(tmp_path):
    import shutil
    float_copy = tmp_path / "float.onnx"
    shutil.copy(resolve_model(None), float_copy)
    with pytest.raises(ModelError, match="QuantizeLinear"):
        qd.take_bytes(float_copy)
    assert float_copy.read_bytes() == resolve_model(None).read_bytes()


def test_the_cli_refuses_to_overwrite_the_float_model(capsys):
    assert qd.main(["--out", str(resolve_model(None))]) == 1
    assert "would overwrite" in capsys.readouterr().err


def test_the_shipped_int8_model_loads_with_its_own_decode_settings():
    from vision.detector_calibration import file_sha256
    from vision.model_files import SHIPPED_INT8_MODEL
    path = resolve_model(SHIPPED_INT8_MODEL)
    with YoloSegModel(SHIPPED_INT8_MODEL) as im, YoloSegModel(resolve_model(None)) as fm:
        assert im.byte_input and im.decode is not None and im.decode.model_sha256 == file_sha256(path)
        assert im.mask_threshold == fm.mask_threshold
        img = cv2.imread(str(PHOTOS[0]), cv2.IMREAD_COLOR)
        a = instances_to_mask(fm.predict(img), img.shape[:2]) > 0
        b = instances_to_mask(im.predict(img), img.shape[:2]) > 0
        assert (a & b).sum() / max(1, (a | b).sum()) > 0.6


def test_the_int8_ranges_are_calibrated_on_the_inputs_predict_feeds(tmp_path):
    # a dark photo: the shipped decode settings' normalisation brightens it before the network,
    # so the calibration must see it brightened too, not as shot
    img = cv2.imread(str(PHOTOS[0]))
    dark = np.clip((img.astype(np.float32) / 255.0) ** 2.2 * 255.0, 0, 255).astype(np.uint8)
    path = tmp_path / "dark.png"
    cv2.imwrite(str(path), dark)
    model = YoloSegModel(resolve_model(None))
    try:
        assert model.photometric is not None
        blob = qd.calibration_blobs(model, [path])[0]
        fed = qd.input_blob(model.model_input(dark)[0])
        as_shot = qd.input_blob(model.letterbox(dark)[0])
    finally:
        model.close()
    assert np.array_equal(blob, fed)
    assert blob.mean() > as_shot.mean() + 0.05
