# The learning benchmark's recipe (benchmarks/bench_learning.py): the quickstart's small tiny Qwen3.5 and CLAP,
# but trained on every step of N demos with random crops and colour jitter, for generalisation to init states
# it never saw. Layered on the quickstart:
#   python -m clap_lightning fit --config configs/quickstart.yaml --config configs/examples/learning_benchmark.yaml
model:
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
  train_stride: 1
  image:
    image_size: 128
    crop_scale: 0.875
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 0.05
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
