"""rl_env_sim: simulated environments and the env_sim node that serves them over ROS 2."""
