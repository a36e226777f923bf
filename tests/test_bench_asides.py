"""bench/asides.py: a run's stepping aside judged by the people's true walks (synthetic traces)."""

from __future__ import annotations

from conftest import load_bench


def _trace(walk, aside_from: float = 2.0, aside_for: float = 2.0, dt: float = 0.25):
    """Polls of a robot at (0, 0) that steps aside north at 0.1 m/s from ``aside_from`` s for ``aside_for`` s,
    with one person at ``walk(t)``."""
    polls, y = [], 0.0
    for k in range(int(20 / dt)):
        t = k * dt
        aside = aside_from <= t < aside_from + aside_for
        polls.append({"t": t, "x": 0.0, "y": y, "state": "driving",
                      "reason": "stepping aside: a person is walking towards the robot" if aside else None,
                      "people": [list(walk(t))]})
        if aside:
            y += 0.1 * dt
    return polls


def test_a_person_walking_through_the_spot_needed_it_one_who_turned_short_did_not():
    b = load_bench("asides")
    through = b.judge(_trace(lambda t: (3.0 - 0.5 * t, 0.0)))
    assert [r["kind"] for r in through] == ["needed"] and through[0]["driven_m"] == 0.2
    # walking at the robot, but turning round 1 m short of it
    turned = b.judge(_trace(lambda t: (3.0 - 0.5 * min(t, 4.0) + 0.5 * max(t - 4.0, 0.0), 0.0)))
    assert [r["kind"] for r in turned] == ["turned"] and turned[0]["closest_true_m"] == 1.0
    # walking past 1 m to the side: the step aside was for nothing either way
    past = b.judge(_trace(lambda t: (3.0 - 0.5 * t, 1.0)))
    assert [r["kind"] for r in past] == ["not needed"]
    s = b.summary(through + turned + past)
    assert s == {"steps": 3, "driven_m": 0.6, "needed_m": 0.2, "turned_m": 0.2, "not needed_m": 0.2}
