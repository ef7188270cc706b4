"""rl_agent: learners as ROS 2 nodes, over pure numpy algorithm cores."""
