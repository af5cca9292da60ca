# The learning benchmark's recipe (benchmarks/bench_learning.py): the quickstart's small tiny Qwen3.5, CLAP with
# its integers zero-padded to 4 digits (fixed_width) and query steps (train_stride 8, no crops or colour
# jitter), on N demos, images and instruction only (the paper's inputs), evaluated on init states it never saw.
# Of the recipes measured (README, "Learning benchmark") it did best: 3 / 10 on 20 demos at steps 2000 and 3000
# of a 3000-step cycle, its own demos' chunk error 0.072 then 0.017 (without fixed_width: 2 / 10 and 0.157 after
# 2000 steps); every step with crops and jitter underfit (0 / 10), the query steps with the robot state
# memorised and lost their place off the demos; 40 demos memorised (4000 / 6000 steps) gave 2 and 1 / 10, DART
# demos (record's action_noise 0.25, with replay_bins 0) 0 / 10 at 2000 steps; VLA-0 with the robot state on 50
# bins (data.state: true, data.state_bins: 50) wrote unseen demos' chunks best (0.066, the demos' mean 0.072)
# and succeeded from 2 / 10 (2 / 10 also with state_noise 0.02), on the DART demos (3000 steps) from 0 / 10.
# Layered on the quickstart:
#   python -m clap_lightning fit --config configs/quickstart.yaml --config configs/examples/learning_benchmark.yaml
model:
  # the integers zero-padded to 4 digits: a column sits at a fixed distance from its step's start
  representation:
    class_path: clap_lightning.representations.ClapRepresentation
    init_args:
      horizon: 8
      fixed_width: true
  # the quickstart's one cycle, over this run's steps (bench_learning.py sets both to its largest --steps)
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.OneCycleLR
    init_args:
      max_lr: 0.003
      total_steps: 2000
      pct_start: 0.1
data:
  source:
    class_path: clap_lightning.data.SimulatorDemoSource
    init_args:
      root: data/bench_demos
      init_states: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
      # the quickstart's binned replays (bench_learning.py --replay_bins sets it): the demos' actions on the
      # policy's grid, their rendering in two processes
      replay_bins: 1000
  val_source: null
  val_episodes: 0
  state: false
trainer:
  max_epochs: -1
  max_steps: 2000
  check_val_every_n_epoch: null
  limit_val_batches: 0
  num_sanity_val_steps: 0
  default_root_dir: runs/bench_learning
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/bench_learning/checkpoints
        filename: "{step}"
        every_n_train_steps: 500
        save_last: true
        save_top_k: -1
