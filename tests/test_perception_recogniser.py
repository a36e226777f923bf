"""The recogniser reads a self-describing ONNX model and applies per-class thresholds."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

from robotd.perception.recogniser import ModelError, ModelInfo, Recogniser  # noqa: E402

CLASSES = ("background", "water_bottle", "power_outlet", "robot", "trash_can")


def _tiny_model(path, info: ModelInfo | None, n_out: int = 5) -> None:
    """Global average of each RGB channel → linear → sigmoid: class k fires on a colour."""
    w = np.zeros((3, n_out), np.float32)
    b = np.full((n_out,), -3.0, np.float32)
    # mean channel values are in normalised units ((x/255 - 0.5) / 0.5 → -1..1)
    w[0, 1] = 8.0   # red → water_bottle
    w[1, 4] = 8.0   # green → trash_can
    w[2, 3] = 3.5   # blue → robot, but weakly (p ≈ 0.62 on pure blue)
    nodes = [
        helper.make_node("GlobalAveragePool", ["input"], ["gap"]),
        helper.make_node("Flatten", ["gap"], ["flat"]),
        helper.make_node("Gemm", ["flat", "W", "B"], ["logits"]),
        helper.make_node("Sigmoid", ["logits"], ["probs"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, [1, n_out])],
        [helper.make_tensor("W", TensorProto.FLOAT, w.shape, w.ravel()), helper.make_tensor("B", TensorProto.FLOAT, b.shape, b)],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if info is not None:
        helper.set_model_props(model, info.to_metadata())
    onnx.save(model, str(path))


def _info(**kw) -> ModelInfo:
    base = dict(classes=CLASSES, input_size=(16, 16), mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5), thresholds={"robot": 0.7})
    base.update(kw)
    return ModelInfo(**base)


def _solid(bgr) -> np.ndarray:
    return np.full((48, 64, 3), bgr, np.uint8)


def test_metadata_round_trip_and_thresholds(tmp_path):
    p = tmp_path / "m.onnx"
    _tiny_model(p, _info())
    rec = Recogniser(p)
    assert rec.classes == CLASSES
    assert rec.info.input_size == (16, 16)
    assert rec.info.threshold("robot") == 0.7 and rec.info.threshold("trash_can") == 0.6

    probs = rec.probabilities(_solid((0, 0, 255)))  # BGR red
    assert probs["water_bottle"] > 0.99 and probs["trash_can"] < 0.01
    assert rec.present(probs) == [("water_bottle", pytest.approx(probs["water_bottle"]))]

    probs = rec.probabilities(_solid((255, 0, 0)))  # blue: robot at ~0.62, under its 0.7 threshold
    assert 0.6 < probs["robot"] < 0.7
    assert rec.present(probs) == []


def test_lower_threshold_admits_the_weak_class(tmp_path):
    p = tmp_path / "m.onnx"
    _tiny_model(p, _info(thresholds={"robot": 0.55}))
    rec = Recogniser(p)
    assert [c for c, _ in rec.present(rec.probabilities(_solid((255, 0, 0))))] == ["robot"]


def test_missing_corrupt_and_undescribed_models_name_the_file(tmp_path):
    with pytest.raises(ModelError, match="nope.onnx.*does not exist"):
        Recogniser(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ModelError, match="bad.onnx"):
        Recogniser(bad)
    bare = tmp_path / "bare.onnx"
    _tiny_model(bare, None)
    with pytest.raises(ModelError, match="bare.onnx.*robotd.classes"):
        Recogniser(bare)
    wrong = tmp_path / "wrong.onnx"
    _tiny_model(wrong, _info(classes=("a", "b")))
    with pytest.raises(ModelError, match="outputs 5 values"):
        Recogniser(wrong)


def test_class_maps_show_where_each_class_is(tmp_path):
    # red on the left half only: water_bottle's map is high on the left, and the maps average to the logits
    from robotd.perception.recogniser import add_class_maps

    path = tmp_path / "m.onnx"
    _tiny_model(path, _info())
    plain = Recogniser(path)
    assert plain.recognise(_solid((0, 0, 255)))[1] is None
    model = onnx.load(str(path))
    assert add_class_maps(model) and not add_class_maps(model)  # once only
    onnx.save(model, str(path))
    rec = Recogniser(path)
    img = np.full((48, 64, 3), 128, np.uint8)
    img[:, :32] = (0, 0, 255)
    probs, maps = rec.recognise(img)
    assert probs == pytest.approx(plain.probabilities(img), abs=1e-6)
    m = maps["water_bottle"]
    assert m.shape == (16, 16) and m[:, :8].mean() > m[:, 8:].mean() + 5
    for c, p in probs.items():
        assert 1.0 / (1.0 + np.exp(-maps[c].mean())) == pytest.approx(p, abs=1e-5)
