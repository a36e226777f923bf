"""Training can continue from a committed ONNX model or resume an interrupted run."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from robotd.perception import train  # noqa: E402
from robotd.perception.mobilenetv2 import MobileNetV2, calibrate_bn, export_onnx, load_onnx_weights  # noqa: E402


def _random_net(width: float = 0.35, seed: int = 0) -> MobileNetV2:
    """A network with real batch-norm statistics and affine parameters far from identity, so folding
    them into the convolutions matters (a freshly initialised one has near-zero activations)."""
    torch.manual_seed(seed)
    net = MobileNetV2(3, width)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the passes below
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.randn(8, 3, 32, 48))
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
        net.head[1].weight.normal_(0, 0.3)
    return net.eval()


def _ort_probs(path, x: torch.Tensor) -> np.ndarray:
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.concatenate([s.run(None, {"input": x[i:i + 1].numpy()})[0] for i in range(len(x))])


def test_onnx_weights_load_back_into_the_same_network(tmp_path):
    src = _random_net()
    path = tmp_path / "m.onnx"
    export_onnx(src, str(path), (32, 48), {"robotd.classes": "[]"})
    x = torch.randn(3, 3, 32, 48)
    want = _ort_probs(path, x)
    assert not src.training
    with torch.no_grad():
        assert np.abs(torch.sigmoid(src(x)).numpy() - want).max() < 2e-4
    assert want.std(axis=0).max() > 0.05  # the outputs depend on the input: a comparison that can fail

    net = MobileNetV2(3, 0.35)
    load_onnx_weights(net, str(path))
    net.eval()
    with torch.no_grad():
        got = torch.sigmoid(net(x)).numpy()
    assert np.abs(got - want).max() < 2e-4

    # batch norms re-derived from data: still the same function in eval mode, and now with real statistics
    calibrate_bn(net, [torch.randn(8, 3, 32, 48) for _ in range(2)])
    with torch.no_grad():
        got = torch.sigmoid(net(x)).numpy()
    assert np.abs(got - want).max() < 2e-4
    bn = net.features[0][1]
    assert not torch.allclose(bn.running_var, torch.ones_like(bn.running_var), atol=1e-3)
    # and the exported-again model is the same model
    again = tmp_path / "again.onnx"
    export_onnx(net, str(again), (32, 48), {})
    assert np.abs(_ort_probs(again, x) - want).max() < 2e-4


def test_onnx_of_another_width_is_refused_naming_the_file(tmp_path):
    path = tmp_path / "wide.onnx"
    export_onnx(_random_net(width=0.5), str(path), (32, 48), {})
    with pytest.raises(SystemExit, match="wide.onnx"):
        load_onnx_weights(MobileNetV2(3, 0.35), str(path))


def _colour_dataset(root, n: int = 10) -> None:
    """Red images are 'red', blue ones 'blue', both halves 'blue+red', grey ones background."""
    rng = np.random.default_rng(0)
    colours = {"background": [(128, 128, 128)], "red": [(0, 0, 220)], "blue": [(220, 0, 0)], "blue+red": [(220, 0, 0), (0, 0, 220)]}
    for folder, cols in colours.items():
        (root / folder).mkdir(parents=True)
        for i in range(n):
            im = rng.integers(0, 40, (48, 64, 3)).astype(np.uint8)
            for k, c in enumerate(cols):
                im[:, k * 64 // len(cols):(k + 1) * 64 // len(cols)] += np.array(c, np.uint8)
            cv2.imwrite(str(root / folder / f"{folder}_{i:03d}.png"), im)


# enough training for the tiny network to tell the colours apart (4 epochs at 5e-3 left it constant)
LEARNS = ["--epochs", "12", "--lr", "2e-2", "--warmup", "0.05"]
ARGS = ["--width", "0.35", "--size", "32x48", "--batch", "8", "--threads", "1", "--patience", "10"]


def _probs(model_dir, images) -> np.ndarray:
    from robotd.perception.recogniser import Recogniser

    rec = Recogniser(model_dir / "model.onnx")
    return np.array([[rec.probabilities(im)[c] for c in rec.classes] for im in images])


def test_resume_continues_the_run_exactly(tmp_path, monkeypatch):
    data = tmp_path / "data"
    _colour_dataset(data)
    images = [cv2.imread(str(p)) for p in sorted(data.glob("*/*.png"))[::7]]
    assert train.main([str(data), "--out", str(tmp_path / "once"), "--epochs", "3", *ARGS]) == 0

    # the same run killed right after its second checkpoint, then resumed
    real_save, saves = torch.save, []

    def save_then_die(obj, f, *args, **kw):
        real_save(obj, f, *args, **kw)
        saves.append(f)
        if len(saves) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train.main([str(data), "--out", str(tmp_path / "cut"), "--epochs", "3", *ARGS])
    monkeypatch.setattr(torch, "save", real_save)
    assert not (tmp_path / "cut" / "model.onnx").exists()
    assert train.main([str(data), "--out", str(tmp_path / "cut"), "--epochs", "3", "--resume", *ARGS]) == 0
    a, b = _probs(tmp_path / "once", images), _probs(tmp_path / "cut", images)
    assert np.abs(a - b).max() < 2e-4
    assert "| 3 |" in (tmp_path / "cut" / "REPORT.md").read_text()


def test_init_from_onnx_starts_where_that_model_was(tmp_path):
    data = tmp_path / "data"
    _colour_dataset(data)
    images = [cv2.imread(str(p)) for p in sorted(data.glob("*/*.png"))[::7]]
    assert train.main([str(data), "--out", str(tmp_path / "first"), *LEARNS, *ARGS]) == 0
    # an (almost) zero learning rate: the continued model must still be the first one, not a fresh network
    assert train.main([str(data), "--out", str(tmp_path / "next"), "--epochs", "1", "--lr", "1e-9",
                       "--init-from", str(tmp_path / "first" / "model.onnx"), *ARGS]) == 0
    a, b = _probs(tmp_path / "first", images), _probs(tmp_path / "next", images)
    assert a.std(axis=0).max() > 0.1  # the first model tells the images apart: a fresh network would not
    # the batch norms keep the statistics derived for the fine-tune (updated from small augmented batches
    # they drifted: up to 0.4 apart on the same image after this one epoch)
    assert np.abs(a - b).max() < 1e-3
    assert "from `" in (tmp_path / "next" / "REPORT.md").read_text()
    other = tmp_path / "other"
    other.mkdir()
    for f in ("background", "red"):
        (other / f).symlink_to(data / f)
    with pytest.raises(SystemExit, match="classes"):
        train.main([str(other), "--out", str(tmp_path / "bad"), "--init-from", str(tmp_path / "first" / "model.onnx"), *ARGS])


def test_init_from_a_model_at_another_input_size_fine_tunes_it_there(tmp_path):
    """A small-input model continues at a finer input: same weights (convolutions + global pool), new size."""
    data = tmp_path / "data"
    _colour_dataset(data)
    images = [cv2.imread(str(p)) for p in sorted(data.glob("*/*.png"))[::7]]
    assert train.main([str(data), "--out", str(tmp_path / "small"), *LEARNS, *ARGS]) == 0
    big = [a if a != "32x48" else "48x64" for a in ARGS]
    assert train.main([str(data), "--out", str(tmp_path / "big"), "--epochs", "1", "--lr", "1e-9",
                       "--init-from", str(tmp_path / "small" / "model.onnx"), *big]) == 0
    from robotd.perception.recogniser import Recogniser

    assert tuple(Recogniser(tmp_path / "big" / "model.onnx").info.input_size) == (48, 64)
    a, b = _probs(tmp_path / "small", images), _probs(tmp_path / "big", images)
    assert a.std(axis=0).max() > 0.1  # the first model learnt something an untrained one would not show
    # the same weights see a finer image, so the answers change somewhat, but they are the first model's
    # (a fresh network trained as little answers the same for every image: nothing to correlate)
    assert b.std(axis=0).max() > 0.1 and np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.5
