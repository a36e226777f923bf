"""``robotd train DIR --out models/NAME``: train the multi-label recogniser on CPU and export ONNX.

DIR is in the thesis's layout: one folder per class (``background``,
``trash_can``, …) and combination folders for images with several objects
(``water_bottle+trash_can``); a folder's name is its images' label set. The
images are split (seeded) into train / validation / test; training uses BCE
with augmentation (crop/shift, flip, brightness/contrast/colour, blur, noise)
and stops early when the validation loss stops improving. Each class's
threshold is chosen on the validation split (best F1, ties to 0.6, the
thesis's T); the test split gives per-class precision/recall/F1 and mAP.
Written: ``model.onnx`` (with its metadata), ``REPORT.md``, ``report.json``, and after
every epoch ``checkpoint.pt`` (``--resume`` continues an interrupted run from it).
``--init-from`` starts from an earlier model instead of from scratch: one of our ONNX
exports (batch norms re-derived from the data, see ``mobilenetv2.load_onnx_weights``) or a
``checkpoint.pt``. With ``--max-minutes`` the learning-rate schedule is fitted to the time
budget as well as to the epoch plan, so a run cut short by its budget still anneals.
Needs the ``train`` extra (torch).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from robotd.perception.localiser import IMAGE_EXTS
from robotd.perception.recogniser import DEFAULT_THRESHOLD, ModelInfo

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def scan_dataset(root: Path) -> tuple[list[str], list[Path], np.ndarray]:
    """(classes, image paths, (n, k) 0/1 labels) from the folder names."""
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    if not folders:
        raise SystemExit(f"{root}: no class folders (expected e.g. background/, trash_can/, water_bottle+trash_can/)")
    classes: list[str] = []
    for f in folders:
        for c in f.name.split("+"):
            if c not in classes:
                classes.append(c)
    # background first, then the rest sorted: a stable output order whatever folders exist
    classes = (["background"] if "background" in classes else []) + sorted(c for c in classes if c != "background")
    paths, labels = [], []
    for f in folders:
        names = set(f.name.split("+"))
        y = np.array([c in names for c in classes], np.float32)
        for p in sorted(f.iterdir()):
            if p.suffix.lower() in IMAGE_EXTS:
                paths.append(p)
                labels.append(y)
    if not paths:
        raise SystemExit(f"{root}: the class folders hold no images")
    return classes, paths, np.stack(labels)


def split_of(path: Path, val: float, test: float) -> str:
    """A split by a hash of the file name: stable when the dataset grows."""
    h = int(hashlib.sha1(path.name.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return "test" if h < test else "val" if h < test + val else "train"


def load_images(paths: list[Path], size: tuple[int, int], pad: float) -> tuple[np.ndarray, np.ndarray]:
    """RGB images at ``pad`` × the input size (for augmentation crops), and at the input size
    resized exactly as ``Recogniser.preprocess`` does (for evaluation)."""
    h, w = size
    H, W = int(round(h * pad)), int(round(w * pad))
    big = np.empty((len(paths), H, W, 3), np.uint8)
    exact = np.empty((len(paths), h, w, 3), np.uint8)
    for i, p in enumerate(paths):
        im = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if im is None:
            raise SystemExit(f"{p}: cannot be read as an image")
        big[i] = cv2.cvtColor(cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        exact[i] = cv2.cvtColor(cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    return big, exact


def average_precision(scores: np.ndarray, truth: np.ndarray) -> float:
    """Area under the precision–recall curve (all-points interpolation, as in VOC 2010+)."""
    if truth.sum() == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    t = truth[order]
    tp = np.cumsum(t)
    fp = np.cumsum(1 - t)
    rec = tp / truth.sum()
    prec = tp / np.maximum(tp + fp, 1e-9)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[1.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def prf(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    tp = float(np.sum(pred & truth))
    fp = float(np.sum(pred & ~truth))
    fn = float(np.sum(~pred & truth))
    p = tp / (tp + fp) if tp + fp else 1.0
    r = tp / (tp + fn) if tp + fn else 1.0
    f = 2 * p * r / (p + r) if p + r else 0.0
    return p, r, f


def metrics(probs: np.ndarray, labels: np.ndarray, classes: list[str], thresholds: dict[str, float]) -> dict:
    per = {}
    aps = []
    for k, c in enumerate(classes):
        t = labels[:, k] > 0.5
        p, r, f = prf(probs[:, k] >= thresholds.get(c, DEFAULT_THRESHOLD), t)
        ap = average_precision(probs[:, k], t.astype(np.float64))
        per[c] = {"precision": p, "recall": r, "f1": f, "ap": ap, "support": int(t.sum())}
        if not math.isnan(ap):
            aps.append(ap)
    exact = float(np.mean(np.all((probs >= np.array([thresholds.get(c, DEFAULT_THRESHOLD) for c in classes])) == (labels > 0.5), axis=1)))
    return {"per_class": per, "mAP": float(np.mean(aps)) if aps else float("nan"), "exact_match": exact, "n": int(len(labels))}


def pick_thresholds(probs: np.ndarray, labels: np.ndarray, classes: list[str]) -> dict[str, float]:
    out = {}
    grid = np.round(np.arange(0.3, 0.91, 0.05), 2)
    for k, c in enumerate(classes):
        t = labels[:, k] > 0.5
        best, best_f = DEFAULT_THRESHOLD, prf(probs[:, k] >= DEFAULT_THRESHOLD, t)[2]
        for th in grid:
            f = prf(probs[:, k] >= th, t)[2]
            if f > best_f + 1e-9:
                best, best_f = float(th), f
        out[c] = best
    return out


def centre_offsets(root: Path) -> dict[str, float]:
    """Per class, the median depth from an object's nearest visible surface to its centre, from
    the dataset's truth (labels.json, when the dataset has one)."""
    path = root / "labels.json"
    if not path.exists():
        return {}
    per: dict[str, list[float]] = {}
    for im in json.loads(path.read_text()).get("images", []):
        for o in im.get("objects", []):
            if "distance" in o and "surface_distance" in o:
                # surface_distance is a depth along the optical axis; make it a range along the bearing
                rng = float(o["surface_distance"]) / max(0.2, math.cos(float(o.get("bearing", 0.0))))
                per.setdefault(o["class"], []).append(float(o["distance"]) - rng)
    return {c: round(float(np.median(v)), 4) for c, v in per.items() if v}


def init_model(net, path: Path, classes: list[str], size: tuple[int, int], calibration) -> None:
    """Load ``path`` (an ONNX export or a checkpoint.pt) into ``net``; its classes must be this run's.

    The input size may differ: MobileNetV2 is convolutions and a global average pool, so the same
    weights run at any input, which is how a small model is fine-tuned at a finer resolution. The
    batch-norm statistics are re-derived at this run's size (features of a larger image differ).
    """
    import torch

    from robotd.perception.mobilenetv2 import calibrate_bn, load_onnx_weights

    if not path.exists():
        raise SystemExit(f"--init-from {path}: no such file")
    if path.suffix == ".onnx":
        from robotd.perception.recogniser import Recogniser

        info = Recogniser(path).info
        if list(info.classes) != classes:
            raise SystemExit(f"--init-from {path}: classes {list(info.classes)}; this run has {classes}")
        if tuple(info.input_size) != tuple(size):
            print(f"--init-from {path}: its input {tuple(info.input_size)} → this run's {tuple(size)}")
        load_onnx_weights(net, str(path))
        calibrate_bn(net, calibration())
    else:
        ck = torch.load(path, weights_only=False)
        if ck["classes"] != classes:
            raise SystemExit(f"--init-from {path}: classes {ck['classes']}; this run has {classes}")
        net.load_state_dict(ck["best_state"] or ck["net"])
        if tuple(ck["input_size"]) != tuple(size):
            print(f"--init-from {path}: its input {tuple(ck['input_size'])} → this run's {tuple(size)}")
            calibrate_bn(net, calibration())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotd train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, help="dataset folder (one sub-folder per class or class combination)")
    ap.add_argument("--out", type=Path, required=True, help="output folder, e.g. models/mine")
    ap.add_argument("--width", type=float, default=0.5, help="MobileNetV2 width multiplier (alpha)")
    ap.add_argument("--size", default="120x160", help="input HxW")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--patience", type=int, default=5, help="early stop after this many epochs without a better validation loss")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--val", type=float, default=0.1)
    ap.add_argument("--test", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="training time budget: no epoch starts that would not end within it, and the learning rate "
                         "anneals by then (keeps the best epoch)")
    ap.add_argument("--warmup", type=float, default=0.15, help="fraction of the schedule spent warming the learning rate up")
    ap.add_argument("--init-from", type=Path, default=None,
                    help="start from this model (our model.onnx export, or a checkpoint.pt) instead of from scratch")
    ap.add_argument("--resume", action="store_true", help="continue the run whose OUT/checkpoint.pt exists")
    ap.add_argument("--freeze-bn", action=argparse.BooleanOptionalAction, default=None,
                    help="keep the batch norms' statistics fixed while training (default: on with --init-from, whose "
                         "statistics were just derived from this data; off from scratch)")
    a = ap.parse_args(argv)
    if a.resume and a.init_from is not None:
        ap.error("--resume continues a run; --init-from starts a new one from a model: pick one")
    try:
        import torch
        import torch.nn.functional as F
    except ImportError:
        print("robotd train needs torch: pip install 'robotd[train]'", file=sys.stderr)
        return 2
    from robotd.perception.mobilenetv2 import MobileNetV2, export_onnx

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    h, w = (int(v) for v in a.size.lower().split("x"))
    classes, paths, labels = scan_dataset(a.data)
    splits = np.array([split_of(p, a.val, a.test) for p in paths])
    print(f"{len(paths)} images, classes {classes}; train {np.sum(splits == 'train')}, val {np.sum(splits == 'val')}, test {np.sum(splits == 'test')}")
    t_load = time.time()
    pad = 1.12
    imgs, imgs_eval = load_images(paths, (h, w), pad)
    print(f"loaded in {time.time() - t_load:.0f} s")
    mean = torch.tensor(MEAN).view(1, 3, 1, 1)
    std = torch.tensor(STD).view(1, 3, 1, 1)
    H, W = imgs.shape[1:3]

    def to_tensor(batch: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0)

    def centre(batch: np.ndarray) -> torch.Tensor:
        # evaluation sees the whole image resized like the daemon does
        return (to_tensor(batch) - mean) / std

    def augment(batch: np.ndarray) -> torch.Tensor:
        n = len(batch)
        out = np.empty((n, h, w, 3), np.uint8)
        for i in range(n):
            # a random crop of 90–100 % of the padded image: shifts and mild zoom, objects stay in
            s = rng.uniform(0.9, 1.0)
            ch, cw = int(H * s), int(W * s)
            y0, x0 = int(rng.integers(0, H - ch + 1)), int(rng.integers(0, W - cw + 1))
            crop = batch[i, y0:y0 + ch, x0:x0 + cw]
            if rng.random() < 0.5:
                crop = crop[:, ::-1]
            out[i] = cv2.resize(np.ascontiguousarray(crop), (w, h), interpolation=cv2.INTER_AREA)
        x = to_tensor(out)
        b = torch.empty(n, 1, 1, 1).uniform_(-0.25, 0.25)
        c = torch.empty(n, 1, 1, 1).uniform_(0.7, 1.3)
        col = torch.empty(n, 3, 1, 1).uniform_(0.9, 1.1)
        m = x.mean(dim=(1, 2, 3), keepdim=True)
        x = ((x - m) * c + m + b) * col
        if rng.random() < 0.3:
            x = F.avg_pool2d(x, 3, 1, 1, count_include_pad=False)
        x = x + torch.randn_like(x) * float(rng.uniform(0, 0.04))
        return (x.clamp_(0, 1) - mean) / std

    tr = np.nonzero(splits == "train")[0]
    va = np.nonzero(splits == "val")[0]
    te = np.nonzero(splits == "test")[0]
    ytr = torch.from_numpy(labels)
    net = MobileNetV2(len(classes), a.width)
    ckpt_path = a.out / "checkpoint.pt"
    if a.init_from is not None:
        init_model(net, a.init_from, classes, (h, w), lambda: (centre(imgs_eval[tr[s:s + 64]]) for s in range(0, min(len(tr), 512), 64)))
        print(f"initialised from {a.init_from}")
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    steps_per_epoch = max(1, math.ceil(len(tr) / a.batch))
    total_steps = a.epochs * steps_per_epoch

    def lr_at(progress: float) -> float:
        # one-cycle: linear warm-up from lr/25, cosine down to lr/1e4 (torch's OneCycleLR defaults)
        progress = min(1.0, max(0.0, progress))
        if progress < a.warmup:
            return a.lr / 25 + (a.lr - a.lr / 25) * progress / a.warmup
        q = (progress - a.warmup) / max(1e-9, 1 - a.warmup)
        return a.lr / 1e4 + (a.lr - a.lr / 1e4) * 0.5 * (1 + math.cos(math.pi * q))

    def predict(idx: np.ndarray) -> np.ndarray:
        net.eval()
        outs = []
        with torch.no_grad():
            for s in range(0, len(idx), 128):
                outs.append(torch.sigmoid(net(centre(imgs_eval[idx[s:s + 128]]))).numpy())
        return np.concatenate(outs) if outs else np.zeros((0, len(classes)))

    def bce(probs: np.ndarray, y: np.ndarray) -> float:
        p = np.clip(probs, 1e-6, 1 - 1e-6)
        return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))

    best_loss, best_state, bad = float("inf"), None, 0
    history: list[dict] = []
    start_epoch, step, elapsed_before = 0, 0, 0.0
    init_from = str(a.init_from) if a.init_from is not None else None
    if a.resume:
        if not ckpt_path.exists():
            raise SystemExit(f"--resume: {ckpt_path} does not exist")
        ck = torch.load(ckpt_path, weights_only=False)
        if ck["classes"] != classes or ck["input_size"] != [h, w] or ck["width"] != a.width:
            raise SystemExit(f"--resume: {ckpt_path} is for classes {ck['classes']}, input {ck['input_size']}, "
                             f"width {ck['width']}; this run has {classes}, {[h, w]}, {a.width}")
        net.load_state_dict(ck["net"])
        opt.load_state_dict(ck["opt"])
        best_loss, best_state, bad = ck["best_loss"], ck["best_state"], ck["bad"]
        history, start_epoch, step, elapsed_before = ck["history"], ck["epoch"], ck["step"], ck["elapsed_s"]
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        init_from = ck.get("init_from")
        print(f"resumed {ckpt_path} after epoch {start_epoch} ({elapsed_before / 60:.1f} min)")
    # Fine-tuning a model keeps its batch-norm statistics as init_model derived them (from this data,
    # at this size): updated from small augmented batches they drift, and in one epoch with no
    # learning at all the model answered up to 0.4 differently on the same images. From scratch they
    # must follow the network as it learns.
    freeze_bn = a.freeze_bn if a.freeze_bn is not None else init_from is not None
    budget_s = max(1.0, 60 * a.max_minutes) if a.max_minutes is not None else None
    t0 = time.time() - elapsed_before
    last_epoch_s = 0.0
    for epoch in range(start_epoch, a.epochs):
        if budget_s is not None and epoch > start_epoch and time.time() - t0 + last_epoch_s > budget_s:
            print(f"stopping: another epoch (~{last_epoch_s:.0f} s) would overrun --max-minutes {a.max_minutes}")
            break
        t_epoch = time.time()
        net.train()
        if freeze_bn:
            for m in net.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.eval()  # uses and keeps the running statistics; its scale and shift still learn
        perm = rng.permutation(tr)
        total = 0.0
        for s in range(0, len(perm), a.batch):
            idx = perm[s:s + a.batch]
            if len(idx) < 2:
                continue
            progress = step / total_steps
            if budget_s is not None:
                progress = max(progress, (time.time() - t0) / budget_s)
            for g in opt.param_groups:
                g["lr"] = lr_at(progress)
            x = augment(imgs[idx])
            loss = F.binary_cross_entropy_with_logits(net(x), ytr[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            total += float(loss.detach()) * len(idx)
        vp = predict(va)
        vloss = bce(vp, labels[va])
        vm = metrics(vp, labels[va], classes, {})
        history.append({"epoch": epoch + 1, "train_loss": total / len(tr), "val_loss": vloss, "val_mAP": vm["mAP"],
                        "val_exact": vm["exact_match"], "elapsed_s": time.time() - t0, "lr": opt.param_groups[0]["lr"]})
        print(f"epoch {epoch + 1:3d}  train {total / len(tr):.4f}  val {vloss:.4f}  val mAP {vm['mAP']:.4f}  exact {vm['exact_match']:.3f}  {time.time() - t0:.0f} s", flush=True)
        stop = False
        if vloss < best_loss - 1e-4:
            best_loss, bad = vloss, 0
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        else:
            bad += 1
            if bad >= a.patience:
                print(f"early stop: no better validation loss for {a.patience} epochs")
                stop = True
        last_epoch_s = time.time() - t_epoch
        a.out.mkdir(parents=True, exist_ok=True)
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "best_loss": best_loss, "best_state": best_state,
                    "bad": bad, "history": history, "epoch": epoch + 1, "step": step, "elapsed_s": time.time() - t0,
                    "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "classes": classes,
                    "input_size": [h, w], "width": a.width, "init_from": init_from}, tmp)
        tmp.replace(ckpt_path)  # never a half-written checkpoint if the run is killed while saving
        if stop:
            break
    assert best_state is not None
    net.load_state_dict(best_state)
    vp = predict(va)
    thresholds = pick_thresholds(vp, labels[va], classes)
    tp = predict(te)
    test = metrics(tp, labels[te], classes, thresholds)
    test_default = metrics(tp, labels[te], classes, {})
    a.out.mkdir(parents=True, exist_ok=True)
    info = ModelInfo(tuple(classes), (h, w), MEAN, STD, thresholds, centre_offset=centre_offsets(a.data))
    meta = info.to_metadata()
    meta["robotd.arch"] = f"MobileNetV2 width {a.width}, input {h}x{w}, sigmoid head"
    meta["robotd.trained_on"] = str(a.data)
    onnx_path = a.out / "model.onnx"
    export_onnx(net, str(onnx_path), (h, w), meta)
    # check the export agrees with torch on the test split
    from robotd.perception.recogniser import Recogniser

    rec = Recogniser(onnx_path)
    k = min(16, len(te))
    ort_p = np.array([[rec.probabilities(cv2.imread(str(paths[i])))[c] for c in classes] for i in te[:k]])
    torch_p = np.array([[v for v in row] for row in predict(te[:k])]) if k else np.zeros((0, len(classes)))
    n_params = sum(p.numel() for p in net.parameters())
    report = {
        "classes": classes, "width": a.width, "input_size": [h, w], "params": n_params,
        "onnx_bytes": onnx_path.stat().st_size, "images": {"train": len(tr), "val": len(va), "test": len(te)},
        "thresholds": thresholds, "history": history, "test": test, "test_at_0.6": test_default,
        "onnx_vs_torch_max_abs": float(np.abs(ort_p - torch_p).max()) if k else None,
        "train_minutes": (time.time() - t0) / 60, "command": "robotd train " + " ".join(argv if argv is not None else sys.argv[1:]),
        "init_from": init_from,
    }
    (a.out / "report.json").write_text(json.dumps(report, indent=1))
    (a.out / "REPORT.md").write_text(render_report(report))
    print(render_report(report))
    return 0


def render_report(r: dict) -> str:
    lines = [
        "# Recogniser training report", "",
        f"Command: `{r['command']}`", "",
        f"MobileNetV2 width {r['width']}, input {r['input_size'][0]}×{r['input_size'][1]}, {r['params']:,} parameters, "
        f"ONNX {r['onnx_bytes'] / 1e6:.2f} MB; trained "
        f"{'from ' + chr(96) + r['init_from'] + chr(96) if r.get('init_from') else 'from scratch'} on the CPU for {r['train_minutes']:.1f} min "
        f"({len(r['history'])} epochs, early stopping on the validation loss).", "",
        f"Images: {r['images']['train']} train, {r['images']['val']} validation, {r['images']['test']} test "
        "(split by a hash of the file name).", "",
        "## Held-out test split (thresholds chosen on the validation split)", "",
        "| class | threshold | precision | recall | F1 | AP | support |", "|---|---|---|---|---|---|---|",
    ]
    for c, m in r["test"]["per_class"].items():
        lines.append(f"| {c} | {r['thresholds'][c]:.2f} | {m['precision']:.4f} | {m['recall']:.4f} | {m['f1']:.4f} | {m['ap']:.4f} | {m['support']} |")
    lines += ["", f"**mAP {r['test']['mAP']:.4f}**; exact label-set match {r['test']['exact_match']:.4f} "
              f"(at the thesis's fixed 0.6: {r['test_at_0.6']['exact_match']:.4f}).", "",
              f"ONNX vs torch, max |Δp| on 16 test images: {r['onnx_vs_torch_max_abs']}", "",
              "## Epochs", "", "| epoch | train loss | val loss | val mAP | val exact | elapsed s |", "|---|---|---|---|---|---|"]
    for h in r["history"]:
        lines.append(f"| {h['epoch']} | {h['train_loss']:.4f} | {h['val_loss']:.4f} | {h['val_mAP']:.4f} | {h['val_exact']:.3f} | {h['elapsed_s']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
