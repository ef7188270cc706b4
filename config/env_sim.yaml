# env_sim parameters: `env_sim --ros-args --params-file config/env_sim.yaml`
env_sim:
  ros__parameters:
    env: FrozenLake-v1
    num_envs: 64
    seed: 0
    max_episode_steps: 0        # 0: the env's own limit (100 for FrozenLake-v1)
    env_options: "{is_slippery: true}"
    resend_period: 1.0
    qos_depth: 100
