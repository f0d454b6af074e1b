"""Reading and writing ROS logs: MCAP, ROS 1 bags, ROS 2 bags."""
