"""robotd: semantic navigation for TurtleBot3-class robots, one asyncio daemon, no ROS."""

__version__ = "0.1.0"
