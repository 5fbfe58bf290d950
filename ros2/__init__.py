"""trailerflock in ROS 2: the live bridge (`trailerflock ros2`), a ROS 2 node playing a robot, and
the MCAP export (`trailerflock export RUN --mcap FILE`). docs/ros2.md."""
