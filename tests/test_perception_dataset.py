"""Template views: one per distinct look of the object, none repeated."""

from __future__ import annotations

import cv2
import numpy as np

from robotd.perception.dataset import render_templates


def test_symmetric_object_gets_no_repeated_views(tmp_path):
    counts = render_templates(tmp_path, views=8)
    # the sim's robot is a cube with one texture on all four faces: views over a quarter turn
    # at the same 45° step; the trash can's label faces one way: views all round
    assert counts["robot"] == 2 and counts["trash_can"] == 8 and counts["power_outlet"] == 3
    for cls in ("robot", "trash_can", "water_bottle"):
        ims = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted((tmp_path / cls).glob("*.png"))]
        assert all(im is not None and im.shape[2] == 4 for im in ims)
        for i in range(len(ims)):
            for j in range(i + 1, len(ims)):
                same = ims[i].shape == ims[j].shape and np.abs(ims[i].astype(np.int16) - ims[j]).mean() < 1.0
                assert not same, f"{cls}: views {i} and {j} are the same image"
