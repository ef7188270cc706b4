# learner parameters: `learner --ros-args --params-file config/learner.yaml`
learner:
  ros__parameters:
    algorithm: q_learning
    mode: train
    policy_path: runs/q_table
    max_steps: 200000
    checkpoint_every: 0
    log_every: 200
    alpha: 0.1
    gamma: 0.99
    epsilon_start: 1.0
    epsilon_end: 0.05
    epsilon_decay_steps: 50000
    seed: 0
