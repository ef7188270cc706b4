# replay_buffer parameters: `replay_buffer --ros-args --params-file config/replay_buffer.yaml`
replay_buffer:
  ros__parameters:
    capacity: 1000            # the notes' sliding window
    batch_size: 32
    seed: 0
    persist_path: runs/replay.npz
    persist_every: 1000
