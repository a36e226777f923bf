"""Mapping: odometry + scan-matching graph SLAM, localisation on saved maps, ROS map files.

Modules, one algorithm each: ``grid`` (log-odds occupancy, ray casting),
``scan_matcher`` (correlative search + Gauss–Newton refinement), ``submaps``,
``loop_closure``, ``pose_graph``, ``slam`` (the pipeline), ``localization``
(scan-to-map tracking on a saved map), ``map_files`` (ROS map_server format),
``carmen`` (log reader), ``evaluation`` (relations metric, ATE) and ``service``
(the daemon's asyncio service).
"""
