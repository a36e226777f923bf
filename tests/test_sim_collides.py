"""World.collides skips the exact check near a point it checked (the physics calls it twice a
step on the event loop); the answers must be exactly those of the full check."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.world import load_world


@pytest.mark.parametrize("world", ["testbed", "house"])
def test_collides_answers_like_the_full_check_along_random_walks(world):
    w = load_world(world, people=True)
    rng = np.random.default_rng(1)
    x0, y0, x1, y1 = w.bounds
    skipped = hits = 0
    for i in range(6000):
        if i % 300 == 0:  # a fresh walk somewhere else (and a jump the shortcut must notice)
            x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        x += rng.normal(0.0, 0.01)
        y += rng.normal(0.0, 0.01)
        w.set_time(i * 0.05)
        radius = 0.105 if i % 5 else 0.25
        before = w._clear
        got = w.collides(x, y, radius)
        skipped += w._clear is before and before is not None
        kept = w._clear
        w._clear = None  # the full check
        assert got == w.collides(x, y, radius), (x, y, radius)
        w._clear = kept
        hits += got is not None
    assert hits > 100  # the walks do touch walls, objects and people
    assert skipped > 1000  # and the shortcut is taken


def test_moving_an_object_is_seen_at_once():
    w = load_world("testbed")
    o = w.object("water_bottle#1")
    x, y = o.x - 0.6, o.y
    assert w.collides(x, y, 0.105) is None  # a free spot beside it, now remembered as clear
    w.move_object(o.name, x, y)
    assert w.collides(x, y, 0.105) == o.name
