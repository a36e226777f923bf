"""Map files in ROS map_server format: pixel semantics, origin, y flip, atomic writes, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from robotd.mapping import map_files as mf
from robotd.mapping.grid import ProbabilityGrid


def _occupancy() -> np.ndarray:
    occ = np.full((4, 6), -1, np.int8)  # row 0 = lowest y
    occ[0, 0] = 100  # the lower-left cell: occupied
    occ[0, 1] = 0  # free
    occ[3, 5] = 100  # the upper-right cell
    occ[2, 2] = 10  # "probably free" → free
    occ[2, 3] = 50  # undecided → unknown
    return occ


def _image(d):
    """The image the YAML names (each save writes a fresh one; the YAML's rename commits it)."""
    for line in (d / "map.yaml").read_text().splitlines():
        if line.startswith("image:"):
            return d / line.split(":", 1)[1].strip()
    raise AssertionError("no image: line")


def _graph(d):
    for line in (d / "map.yaml").read_text().splitlines():
        if line.startswith("graph:"):
            return d / line.split(":", 1)[1].strip()
    raise AssertionError("no graph: line")


def _read_pgm(path):
    data = path.read_bytes()
    assert data.startswith(b"P5")
    return mf.decode_pgm(data)


def test_pixels_follow_map_server_trinary_semantics(tmp_path):
    d = tmp_path / "lab"
    mf.save_map(d, mf.MapData(_occupancy(), 0.05, (-1.5, 2.25, 0.0)))
    px = _read_pgm(_image(d))
    assert px.shape == (4, 6)
    # the image's first row is the highest y: cell (row 0, col 0) is the bottom-left pixel
    assert px[3, 0] == 0  # occupied
    assert px[3, 1] == 254  # free
    assert px[0, 5] == 0  # the top-right pixel is cell (3, 5)
    assert px[1, 2] == 254  # 10 % → free
    assert px[1, 3] == 205  # 50 % → unknown
    assert px[0, 0] == 205  # never seen
    # what map_server computes from those pixels (negate 0): p = (255 - v) / 255
    p = (255 - px.astype(float)) / 255
    assert (p[px == 0] > 0.65).all() and (p[px == 254] < 0.196).all()
    assert ((p[px == 205] >= 0.196) & (p[px == 205] <= 0.65)).all()
    # an independent reader agrees (OpenCV)
    import cv2

    assert np.array_equal(cv2.imread(str(_image(d)), cv2.IMREAD_UNCHANGED), px)


def test_yaml_has_the_map_server_fields_and_round_trips(tmp_path):
    d = tmp_path / "lab"
    mf.save_map(d, mf.MapData(_occupancy(), 0.05, (-1.5, 2.25, 0.0)))
    y = (d / "map.yaml").read_text()
    assert _image(d).suffix == ".pgm"
    for line in ("resolution: 0.050000", "origin: [-1.500000, 2.250000, 0.000000]", "negate: 0",
                 "occupied_thresh: 0.65", "free_thresh: 0.196"):
        assert line in y
    back = mf.load_map(d)
    exp = _occupancy()
    exp[2, 2] = 0  # trinary: 10 % was written as free
    exp[2, 3] = -1  # 50 % as unknown
    assert np.array_equal(back.occupancy, exp)
    assert back.resolution == pytest.approx(0.05)
    assert back.origin == pytest.approx((-1.5, 2.25, 0.0))


def test_origin_is_the_lower_left_corner_of_a_grid(tmp_path):
    """A wall hit at a known map position lands in the pixel map_server would put there."""
    g = ProbabilityGrid(0.05)
    for _ in range(3):  # the hit is in cell x∈[2.00,2.05), y∈[1.00,1.05)
        g.insert_scan(np.array([0.0, 0.0]), np.array([[2.02, 1.01]]))
    ox, oy = g.origin_xy
    d = tmp_path / "m"
    mf.save_map(d, mf.MapData(g.to_ros(), g.resolution, (ox, oy, 0.0)))
    back = mf.load_map(d)
    px = _read_pgm(_image(d))
    h = px.shape[0]
    # map_server: pixel (i, j) covers x = origin.x + j·res, y = origin.y + (h - 1 - i)·res
    j = int((2.02 - back.origin[0]) / back.resolution)
    i = h - 1 - int((1.01 - back.origin[1]) / back.resolution)
    assert px[i, j] == 0
    assert (px == 0).sum() == 1


def test_writes_are_atomic_and_leave_no_temporary_files(tmp_path):
    d = tmp_path / "m"
    mf.save_map(d, mf.MapData(_occupancy(), 0.05, (0.0, 0.0, 0.0), {"poses": np.zeros((2, 3))}))
    mf.save_map(d, mf.MapData(np.zeros((2, 2), np.int8), 0.1, (1.0, 1.0, 0.0), {"poses": np.ones((3, 3))}))
    # the second save's three files, nothing of the first, no temporaries
    assert sorted(p.name for p in d.iterdir()) == sorted(["map.yaml", _image(d).name, _graph(d).name])
    back = mf.load_map(d)
    assert back.occupancy.shape == (2, 2) and back.graph["poses"].shape == (3, 3)


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda d: _image(d).write_bytes(_image(d).read_bytes()[:-5]), "truncated"),
        (lambda d: _image(d).write_bytes(b"GIF89a nonsense"), "PGM"),
        (lambda d: _image(d).unlink(), "missing"),
        (lambda d: (d / "map.yaml").write_text("image: map.pgm\nresolution: fast\n"), "bad field"),
        (lambda d: (d / "map.yaml").write_text("image: ../../etc/passwd\nresolution: 0.05\norigin: [0, 0, 0]\n"), "outside"),
        (lambda d: _graph(d).write_bytes(b"not a zip"), "pose graph"),
    ],
)
def test_damaged_maps_raise_a_clear_error(tmp_path, damage, needle):
    d = tmp_path / "m"
    mf.save_map(d, mf.MapData(_occupancy(), 0.05, (0.0, 0.0, 0.0), {"poses": np.zeros((1, 3))}))
    damage(d)
    with pytest.raises(mf.MapFileError, match=needle):
        mf.load_map(d)


def test_unknown_map_is_a_key_error(tmp_path):
    with pytest.raises(KeyError):
        mf.load_map(tmp_path / "nothing")


@pytest.mark.parametrize("name", ["../etc", "a/b", "", "x" * 65, "lab.yaml", "..", "café", " lab"])
def test_bad_names_are_refused(name):
    with pytest.raises(ValueError, match="invalid map name"):
        mf.validate_name(name)


@pytest.mark.parametrize("name", ["lab", "Lab_2", "floor-3", "x" * 64])
def test_good_names_pass(name):
    assert mf.validate_name(name) == name
