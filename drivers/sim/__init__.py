"""The built-in simulator: a world, differential-drive physics, a raycast lidar and camera.

``build_sim(cfg, clock)`` gives a ``Simulation`` whose ``lidar``, ``camera`` and
``base`` implement the Protocols in ``drivers.base``; ``render_view`` and
``object_boxes`` (``drivers.sim.camera``) render views and exact ground truth offline.
"""

from drivers.sim.simulation import Simulation, build_sim

__all__ = ["Simulation", "build_sim"]
