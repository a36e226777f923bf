"""MobileNetV2 (Sandler et al. 2018) in plain torch, with a multi-label sigmoid head.

Written out here because PyPI's torchvision does not import beside the CPU
torch wheel this project pins. The layer table is the paper's (and the
thesis's Figure 4.3); ``width`` scales the channels like Keras's ``alpha``.
Imported only by training and the benchmarks (the daemon runs the ONNX export).
"""

from __future__ import annotations

import torch
from torch import nn

# t (expansion), c (channels), n (repeats), s (stride of the first)
CONFIG = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)]


def _make_divisible(v: float, divisor: int = 8) -> int:
    new = max(divisor, int(v + divisor / 2) // divisor * divisor)
    return new + divisor if new < 0.9 * v else new


def _conv_bn(cin: int, cout: int, k: int, s: int, groups: int = 1, act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    """1×1 expansion → 3×3 depth-wise → 1×1 linear projection, with a skip when shapes agree."""

    def __init__(self, cin: int, cout: int, stride: int, t: int) -> None:
        super().__init__()
        hidden = cin * t
        self.skip = stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if t != 1:
            layers.append(_conv_bn(cin, hidden, 1, 1))
        layers += [_conv_bn(hidden, hidden, 3, stride, groups=hidden), _conv_bn(hidden, cout, 1, 1, act=False)]
        self.block = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.skip else y


class MobileNetV2(nn.Module):
    """Feature extractor + dropout + one linear layer; ``forward`` returns logits (one per class)."""

    def __init__(self, n_classes: int, width: float = 1.0, dropout: float = 0.2) -> None:
        super().__init__()
        cin = _make_divisible(32 * width)
        last = _make_divisible(1280 * max(1.0, width))
        layers: list[nn.Module] = [_conv_bn(3, cin, 3, 2)]
        for t, c, n, s in CONFIG:
            cout = _make_divisible(c * width)
            for i in range(n):
                layers.append(InvertedResidual(cin, cout, s if i == 0 else 1, t))
                cin = cout
        layers.append(_conv_bn(cin, last, 1, 1))
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.head = nn.Sequential(nn.Dropout(dropout), nn.Linear(last, n_classes))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(torch.flatten(self.pool(self.features(x)), 1))


class WithSigmoid(nn.Module):
    """The exported graph: probabilities, so the ONNX output means the same to every consumer."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(x))


def export_onnx(net: nn.Module, path: str, input_size: tuple[int, int], metadata: dict[str, str]) -> None:
    """Export with sigmoid and write ``metadata`` into the file's metadata_props."""
    import onnx

    net.eval()
    h, w = input_size
    dummy = torch.zeros(1, 3, h, w)
    # the wrapper in eval mode too: the exporter restores the top module's mode afterwards, and a
    # fresh wrapper's is train, which would leave ``net`` training
    torch.onnx.export(WithSigmoid(net).eval(), dummy, path, input_names=["input"], output_names=["probabilities"],
                      opset_version=17, dynamo=False)
    from robotd.perception.recogniser import add_class_maps

    model = onnx.load(path)
    add_class_maps(model)
    del model.metadata_props[:]
    for k, v in metadata.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(model, path)


def conv_bn_pairs(net: nn.Module) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
    """Every convolution with the batch norm that follows it, in forward order."""
    pairs = []
    for m in net.modules():
        if isinstance(m, nn.Sequential) and len(m) >= 2 and isinstance(m[0], nn.Conv2d) and isinstance(m[1], nn.BatchNorm2d):
            pairs.append((m[0], m[1]))
    return pairs


def load_onnx_weights(net: "MobileNetV2", path: str) -> None:
    """Initialise ``net`` from one of our ONNX exports, so training can continue from a committed model.

    The export folds each batch norm into its convolution (eval mode), so the file holds per
    convolution a weight W' and a bias b' and no batch-norm statistics. Here W' goes into the
    convolution and its batch norm becomes a pure shift by b' (γ=1, β=b', μ=0, σ²=1−ε): the
    network in eval mode computes exactly what the file does. Call ``calibrate_bn`` next, or
    training-mode batch statistics would rescale every channel to unit variance.
    Convolutions are matched in graph order (the exporter names them anonymously) and every
    shape, stride and group count must agree, else SystemExit names the first mismatch.
    """
    import onnx
    from onnx import numpy_helper

    model = onnx.load(path)
    init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    pairs = conv_bn_pairs(net)
    if len(convs) != len(pairs):
        raise SystemExit(f"{path}: {len(convs)} convolutions, the network has {len(pairs)} (another architecture or width?)")
    with torch.no_grad():
        for i, (node, (conv, bn)) in enumerate(zip(convs, pairs)):
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
            w = init.get(node.input[1])
            b = init.get(node.input[2]) if len(node.input) > 2 else None
            if w is None or b is None:
                raise SystemExit(f"{path}: convolution {i} ({node.name}) has no constant weight and bias")
            if tuple(w.shape) != tuple(conv.weight.shape) or int(attrs.get("group", 1)) != conv.groups \
                    or tuple(attrs.get("strides", (1, 1))) != tuple(conv.stride):
                raise SystemExit(f"{path}: convolution {i} is {tuple(w.shape)} stride {attrs.get('strides')} group "
                                 f"{attrs.get('group', 1)}, the network's is {tuple(conv.weight.shape)} stride "
                                 f"{tuple(conv.stride)} group {conv.groups}")
            conv.weight.copy_(torch.from_numpy(w.copy()))
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(b.copy()))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        lin = net.head[1]
        gemm = [n for n in model.graph.node if n.op_type == "Gemm"]
        if len(gemm) != 1:
            raise SystemExit(f"{path}: expected one fully connected layer, found {len(gemm)}")
        g = gemm[0]
        trans_b = {a.name: onnx.helper.get_attribute_value(a) for a in g.attribute}.get("transB", 0)
        wl, bl = init[g.input[1]], init[g.input[2]]
        if trans_b == 0:
            wl = wl.T
        if tuple(wl.shape) != tuple(lin.weight.shape):
            raise SystemExit(f"{path}: classifier is {tuple(wl.shape)}, the network's is {tuple(lin.weight.shape)} "
                             "(another class list?)")
        lin.weight.copy_(torch.from_numpy(wl.copy()))
        lin.bias.copy_(torch.from_numpy(bl.copy()))


def calibrate_bn(net: nn.Module, batches) -> None:
    """Give every batch norm the statistics of its input over ``batches`` without changing what the
    network computes in eval mode.

    After ``load_onnx_weights`` a batch norm is a shift by b'; with the convolution output's
    per-channel mean μ and variance σ² measured here, setting running stats (μ, σ²), γ=√(σ²+ε)
    and β=μ+b' is the same function in eval mode (in general: whatever affine map a batch norm
    computes is kept), and in training mode (batch statistics ≈ μ, σ²)
    it is close to it, so fine-tuning starts from the model rather than from a rescaled copy.
    """
    pairs = conv_bn_pairs(net)
    sums: dict[int, list] = {}
    hooks = []
    for i, (conv, _) in enumerate(pairs):
        def hook(_m, _inp, out, i=i):
            o = out.detach().double()
            s = sums.setdefault(i, [0.0, 0.0, 0])
            s[0] = s[0] + o.sum(dim=(0, 2, 3))
            s[1] = s[1] + (o * o).sum(dim=(0, 2, 3))
            s[2] += o.numel() // o.shape[1]
        hooks.append(conv.register_forward_hook(hook))
    net.eval()
    try:
        with torch.no_grad():
            for x in batches:
                net(x)
    finally:
        for h in hooks:
            h.remove()
    if not sums:
        raise ValueError("calibrate_bn: no batches")
    with torch.no_grad():
        for i, (_, bn) in enumerate(pairs):
            s1, s2, n = sums[i]
            mu = s1 / n
            var = (s2 / n - mu * mu).clamp_min(1e-8)
            # the batch norm now computes a·x + c; keep that, with the measured statistics
            a = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
            c = bn.bias.double() - a * bn.running_mean.double()
            bn.running_mean.copy_(mu.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_((a * torch.sqrt(var + bn.eps)).float())
            bn.bias.copy_((a * mu + c).float())
