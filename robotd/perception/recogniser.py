"""Which objects are in the frame: a multi-label classifier run by onnxruntime.

One sigmoid per class (thesis 4.2.1.2: classes are independent, several may be
present). The ONNX file describes itself in its ``metadata_props``:

    robotd.classes     JSON list of class names, in output order
    robotd.input_size  JSON [height, width]
    robotd.mean        JSON [r, g, b] in 0..1 units (input = (rgb/255 - mean) / std)
    robotd.std         JSON [r, g, b]
    robotd.thresholds  JSON {class: threshold}; a class not listed uses 0.6 (the thesis's T)
    robotd.output      "probabilities" (sigmoid inside the graph) or "logits"
    robotd.centre_offset  optional JSON {class: m}: how far behind its lidar-visible surface an
                       object's centre lies (learned from the training set's truth)

The input is NCHW float32 RGB.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

DEFAULT_THRESHOLD = 0.6
META_PREFIX = "robotd."


# the optional second output: per class, its logit in every cell of the last feature map
CLASS_MAPS = "class_maps"


class ModelError(Exception):
    """A model file that cannot be used; the message names the file and says why."""


@dataclass(frozen=True)
class ModelInfo:
    classes: tuple[str, ...]
    input_size: tuple[int, int]  # height, width
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    thresholds: dict[str, float]
    output: str = "probabilities"
    centre_offset: dict[str, float] = field(default_factory=dict)

    def to_metadata(self) -> dict[str, str]:
        return {
            META_PREFIX + "centre_offset": json.dumps(self.centre_offset),
            META_PREFIX + "classes": json.dumps(list(self.classes)),
            META_PREFIX + "input_size": json.dumps(list(self.input_size)),
            META_PREFIX + "mean": json.dumps(list(self.mean)),
            META_PREFIX + "std": json.dumps(list(self.std)),
            META_PREFIX + "thresholds": json.dumps(self.thresholds),
            META_PREFIX + "output": self.output,
        }

    @classmethod
    def from_metadata(cls, meta: dict[str, str], source: str) -> ModelInfo:
        def get(key: str, default: object = None) -> object:
            raw = meta.get(META_PREFIX + key)
            if raw is None:
                if default is None:
                    raise ModelError(f"model {source} lacks metadata {META_PREFIX + key} (export it with robotd train)")
                return default
            if key == "output":
                return raw
            try:
                return json.loads(raw)
            except json.JSONDecodeError:
                raise ModelError(f"model {source}: metadata {META_PREFIX + key} is not JSON: {raw!r}") from None

        classes = tuple(str(c) for c in get("classes"))  # type: ignore[union-attr]
        size = tuple(int(v) for v in get("input_size"))  # type: ignore[union-attr]
        mean = tuple(float(v) for v in get("mean", [0.485, 0.456, 0.406]))  # type: ignore[union-attr]
        std = tuple(float(v) for v in get("std", [0.229, 0.224, 0.225]))  # type: ignore[union-attr]
        th = {str(k): float(v) for k, v in dict(get("thresholds", {})).items()}  # type: ignore[arg-type]
        output = str(get("output", "probabilities"))
        offs = {str(k): float(v) for k, v in dict(get("centre_offset", {})).items()}  # type: ignore[arg-type]
        if len(size) != 2 or len(mean) != 3 or len(std) != 3 or not classes:
            raise ModelError(f"model {source}: metadata has the wrong shape (input_size {size}, mean {mean}, std {std})")
        if output not in ("probabilities", "logits"):
            raise ModelError(f"model {source}: robotd.output must be 'probabilities' or 'logits', not {output!r}")
        return cls(classes, (size[0], size[1]), mean, std, th, output, offs)  # type: ignore[arg-type]

    def threshold(self, name: str) -> float:
        return self.thresholds.get(name, DEFAULT_THRESHOLD)


class Recogniser:
    """``probabilities(image) -> {class: p}`` and ``present(image) -> [(class, p)]`` above threshold."""

    def __init__(self, model_path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(model_path)
        if not self.path.is_file():
            raise ModelError(f"model file {self.path} does not exist (train one with `robotd train`, or set perception.model)")
        opts = ort.SessionOptions()
        # one intra-op thread: the daemon's worker shares two cores with mapping and the API
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises several unrelated types for a bad file
            raise ModelError(f"model file {self.path} cannot be loaded by onnxruntime (corrupt or not ONNX): {e}") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.info = ModelInfo.from_metadata(dict(meta), str(self.path))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        outs = self.session.get_outputs()
        self.output_name = outs[0].name
        # optional: the classifier's logit per cell of the last feature map (``add_class_maps``),
        # which tells the localiser where each class's evidence lies
        self.maps_name = next((o.name for o in outs[1:] if o.name == CLASS_MAPS), None)
        n_out = outs[0].shape[-1] if outs[0].shape else None
        if isinstance(n_out, int) and n_out != len(self.info.classes):
            raise ModelError(f"model {self.path} outputs {n_out} values but its metadata lists {len(self.info.classes)} classes")
        self._mean = np.array(self.info.mean, np.float32).reshape(1, 1, 3)
        self._std = np.array(self.info.std, np.float32).reshape(1, 1, 3)

    @property
    def classes(self) -> tuple[str, ...]:
        return self.info.classes

    def preprocess(self, image_bgr: np.ndarray) -> np.ndarray:
        h, w = self.info.input_size
        x = cv2.resize(image_bgr, (w, h), interpolation=cv2.INTER_AREA)
        x = cv2.cvtColor(x, cv2.COLOR_BGR2RGB).astype(np.float32) * (1.0 / 255.0)
        x = (x - self._mean) / self._std
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def probabilities(self, image_bgr: np.ndarray) -> dict[str, float]:
        return self.recognise(image_bgr)[0]

    def recognise(self, image_bgr: np.ndarray) -> tuple[dict[str, float], dict[str, np.ndarray] | None]:
        """Probabilities, and per class its map of logits over the frame (rows × columns of cells,
        top-left first) when the model has a ``class_maps`` output, else None."""
        names = [self.output_name] + ([self.maps_name] if self.maps_name else [])
        out = self.session.run(names, {self.input_name: self.preprocess(image_bgr)})
        y = out[0].reshape(-1)
        if self.info.output == "logits":
            y = 1.0 / (1.0 + np.exp(-y))
        probs = {c: float(p) for c, p in zip(self.info.classes, y) if math.isfinite(float(p))}
        maps = None
        if self.maps_name and out[1].ndim == 4 and out[1].shape[1] == len(self.info.classes):
            maps = {c: out[1][0, i] for i, c in enumerate(self.info.classes)}
        return probs, maps

    def present(self, probs: dict[str, float], skip: tuple[str, ...] = ("background",)) -> list[tuple[str, float]]:
        """Classes at or above their threshold, most probable first (the background class skipped)."""
        out = [(c, p) for c, p in probs.items() if c not in skip and p >= self.info.threshold(c)]
        return sorted(out, key=lambda cp: -cp[1])


def add_class_maps(model) -> bool:
    """Give an exported graph a second output, ``class_maps`` (1, classes, h, w): the classifier's
    logit per cell of the last feature map, before the global average pool (a class activation
    map, Zhou et al. 2016: its mean over the cells is the class's logit). The localiser uses it to
    choose where to look closer; the probabilities are untouched. An Einsum and an Add, not a
    convolution, so ``load_onnx_weights`` still finds the network's own convolutions only.
    Returns False (graph unchanged) when the graph does not end pool → flatten → Gemm or already
    has the output."""
    import onnx
    from onnx import numpy_helper

    g = model.graph
    if any(o.name == CLASS_MAPS for o in g.output):
        return False
    consumers = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    pools = [n for n in g.node if n.op_type == "GlobalAveragePool"]
    if len(pools) != 1:
        return False
    flat = consumers.get(pools[0].output[0], [])
    gemm = consumers.get(flat[0].output[0], []) if len(flat) == 1 and flat[0].op_type == "Flatten" else []
    if len(gemm) != 1 or gemm[0].op_type != "Gemm":
        return False
    init = {t.name: t for t in g.initializer}
    if gemm[0].input[1] not in init or len(gemm[0].input) < 3 or gemm[0].input[2] not in init:
        return False
    w = numpy_helper.to_array(init[gemm[0].input[1]]).astype(np.float32)
    if not {a.name: onnx.helper.get_attribute_value(a) for a in gemm[0].attribute}.get("transB", 0):
        w = w.T
    b = numpy_helper.to_array(init[gemm[0].input[2]]).astype(np.float32)
    g.initializer.extend([numpy_helper.from_array(np.ascontiguousarray(w), "class_maps.weight"),
                          numpy_helper.from_array(b.reshape(1, -1, 1, 1), "class_maps.bias")])
    g.node.extend([
        onnx.helper.make_node("Einsum", [pools[0].input[0], "class_maps.weight"], ["class_maps.logits"],
                              equation="nchw,kc->nkhw", name="class_maps.einsum"),
        onnx.helper.make_node("Add", ["class_maps.logits", "class_maps.bias"], [CLASS_MAPS], name="class_maps.add"),
    ])
    g.output.append(onnx.helper.make_tensor_value_info(CLASS_MAPS, onnx.TensorProto.FLOAT, [1, len(b), None, None]))
    return True
