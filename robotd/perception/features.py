"""Local-feature detector/descriptor combinations, chosen by name.

The thesis used ORB key-points described with SURF. SURF is patented and absent
from every PyPI OpenCV build, so the combinations here are the ones this OpenCV
offers; ``bench/features.py`` measures them on the Oxford affine pairs and the
localiser's default (``DEFAULT_FEATURES``) is the one that measured best there.

In OpenCV 5 ORB and SIFT are in the main module; AKAZE, BRISK, BEBLID and
TEBLID are in ``cv2.xfeatures2d`` (opencv-contrib). Both places are tried so
that OpenCV 4.x works too.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

try:
    import faiss
except ImportError:  # the matcher falls back to cv2.batchDistance (same matches, ~3× slower)
    faiss = None

# Picked by measurement (bench/features.py on the Oxford graf/boat/bikes/leuven
# pairs, see docs/benchmarks.md "Perception"): as many successes as SIFT at a
# fraction of its time.
DEFAULT_FEATURES = "orb+teblid"
# ORB's border without key-points, for frames (measured: 15 localised sim objects better than
# ORB's default 31 and cost one Oxford pair)
EDGE_THRESHOLD = 15


_faiss_thread = threading.local()


def _faiss_one_thread() -> None:
    # One OpenMP thread, like the recogniser's session: the perception worker shares two cores
    # with mapping and the API, and OpenMP threads spinning after each search cost more than
    # they save (bench/daemon.py: 1.18 cores with 2 threads, 0.98 with 1). The setting is per calling
    # thread (OpenMP's ICVs are thread-local for threads OpenMP did not create), so every
    # worker thread that searches must make it itself, not just the one that built the index.
    if not getattr(_faiss_thread, "done", False):
        faiss.omp_set_num_threads(1)
        _faiss_thread.done = True


def _factory(name: str) -> Callable[..., object]:
    for mod in (cv2, getattr(cv2, "xfeatures2d", None)):
        if mod is not None and hasattr(mod, name):
            return getattr(mod, name)
    raise RuntimeError(f"this OpenCV ({cv2.__version__}) has no {name}; install opencv-contrib-python-headless")


@dataclass
class FeatureSet:
    """Key-point positions (n, 2) float32 pixels and their descriptors (n, d)."""

    points: np.ndarray
    descriptors: np.ndarray | None
    sizes: np.ndarray | None = None
    _index: object = field(default=None, init=False, repr=False, compare=False)

    def __len__(self) -> int:
        return 0 if self.descriptors is None else int(len(self.descriptors))

    def binary_index(self) -> object:
        """An exact Hamming index over these (binary) descriptors, built once: templates are
        matched against every frame."""
        if self._index is None:
            idx = faiss.IndexBinaryFlat(self.descriptors.shape[1] * 8)
            idx.add(np.ascontiguousarray(self.descriptors))
            self._index = idx
        return self._index

    def subset(self, keep: np.ndarray) -> FeatureSet:
        d = None if self.descriptors is None else self.descriptors[keep]
        s = None if self.sizes is None else self.sizes[keep]
        return FeatureSet(self.points[keep], d, s)


class FeatureExtractor:
    """One detector + one descriptor, plus the matcher that suits the descriptor.

    Not thread-safe (OpenCV algorithm objects keep state): give each worker
    thread its own instance.
    """

    def __init__(self, name: str = DEFAULT_FEATURES, n_features: int = 1000, flann: bool = False,
                 levels: int | None = None, edge: int = EDGE_THRESHOLD) -> None:
        self.name = name.lower()
        self.n_features = n_features
        det, _, desc = self.name.partition("+")
        desc = desc or det
        self.edge = edge
        self.levels = levels
        self.detector = self._make_detector(det, n_features, levels, edge)
        self.descriptor = self.detector if desc == det else self._make_descriptor(desc)
        self.binary = desc in ("orb", "beblid", "teblid", "akaze", "brisk", "brief")
        self.flann = flann
        if flann and not self.binary:
            # The thesis's matcher: FLANN kd-tree, 5 trees, 50 checks.
            self.matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 5}, {"checks": 50})
        else:
            self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING if self.binary else cv2.NORM_L2)

    @staticmethod
    def _make_detector(name: str, n: int, levels: int | None = None, edge: int = 31) -> object:
        if name == "orb":
            # edgeThreshold is the border (px, at every pyramid level) where ORB finds nothing
            return _factory("ORB_create")(nfeatures=n, nlevels=levels or 8, edgeThreshold=edge, patchSize=31)
        if name == "sift":
            return _factory("SIFT_create")(nfeatures=n)
        if name == "akaze":
            return _factory("AKAZE_create")()
        if name == "brisk":
            return _factory("BRISK_create")()
        if name == "fast":
            return _factory("FastFeatureDetector_create")()
        raise ValueError(f"unknown detector {name!r}")

    @staticmethod
    def _make_descriptor(name: str) -> object:
        if name == "orb":
            return _factory("ORB_create")()
        if name == "sift":
            return _factory("SIFT_create")()
        # BEBLID/TEBLID's scale factor: 1.00 suits ORB key-points (per the OpenCV docs).
        if name == "beblid":
            return _factory("BEBLID_create")(1.0)
        if name == "teblid":
            return _factory("TEBLID_create")(1.0)
        if name == "brisk":
            return _factory("BRISK_create")()
        if name == "akaze":
            return _factory("AKAZE_create")()
        raise ValueError(f"unknown descriptor {name!r}")

    def clone(self) -> FeatureExtractor:
        """A new extractor with the same settings (OpenCV objects of its own, for another thread)."""
        return FeatureExtractor(self.name, self.n_features, self.flann, self.levels, self.edge)

    def for_templates(self, n_features: int | None = None) -> FeatureExtractor:
        """The same features with a deeper ORB pyramid (12 levels, 9× scale range): one template
        view then matches its object from close up to far away."""
        # a small border: at the coarse levels of a narrow template 31 px would leave nothing
        return FeatureExtractor(self.name, n_features or self.n_features, self.flann, levels=12, edge=15)

    def extract(self, image: np.ndarray, mask: np.ndarray | None = None) -> FeatureSet:
        """Detect and describe; ``image`` BGR or grey uint8."""
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        if self.descriptor is self.detector:
            kps, desc = self.detector.detectAndCompute(gray, mask)
        else:
            kps = self.detector.detect(gray, mask)
            kps, desc = self.descriptor.compute(gray, kps)
        if desc is None or len(kps) == 0:
            return FeatureSet(np.zeros((0, 2), np.float32), None, np.zeros(0, np.float32))
        pts = np.array([k.pt for k in kps], dtype=np.float32)
        sizes = np.array([k.size for k in kps], dtype=np.float32)
        if not self.binary and desc.dtype != np.float32:
            desc = desc.astype(np.float32)
        return FeatureSet(pts, desc, sizes)

    def ratio_matches(self, query: FeatureSet, train: FeatureSet, ratio: float = 0.85) -> np.ndarray:
        """Lowe's ratio test. Returns (k, 3): query index, train index, distance; sorted by distance."""
        if len(query) < 2 or len(train) < 2:
            return np.zeros((0, 3), np.float64)
        if self.flann:
            pairs = self.matcher.knnMatch(query.descriptors, train.descriptors, k=2)
            rows = [(p[0].queryIdx, p[0].trainIdx, p[0].distance) for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
            if not rows:
                return np.zeros((0, 3), np.float64)
            out = np.array(rows, dtype=np.float64)
            return out[np.argsort(out[:, 2], kind="stable")]
        if self.binary and faiss is not None and query.descriptors.shape[1] % 8 == 0:
            # exact brute-force Hamming 2-NN, the same distances as cv2.batchDistance, but faiss
            # compares a query with every template descriptor in one tight popcount loop: 3.5× less
            # CPU at 1000 × 400 (0.63 vs 2.2 ms), and matching was ~2/3 of the localiser's time
            _faiss_one_thread()
            dist, idx = train.binary_index().search(np.ascontiguousarray(query.descriptors), 2)
        else:
            # the same brute-force 2-NN as BFMatcher.knnMatch (identical matches), but as two numpy
            # arrays instead of a list of DMatch objects that Python then has to walk (~10 % of the
            # localiser's time at 1000 × 1000)
            norm = cv2.NORM_HAMMING if self.binary else cv2.NORM_L2
            dist, idx = cv2.batchDistance(query.descriptors, train.descriptors, cv2.CV_32S if self.binary else cv2.CV_32F,
                                          normType=norm, K=2)
        ok = (idx[:, 1] >= 0) & (dist[:, 0] < ratio * dist[:, 1])
        q = np.flatnonzero(ok)
        if len(q) == 0:
            return np.zeros((0, 3), np.float64)
        out = np.column_stack([q, idx[q, 0], dist[q, 0]]).astype(np.float64)
        return out[np.argsort(out[:, 2], kind="stable")]
