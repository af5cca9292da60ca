# The learning benchmark's recipe (benchmarks/bench_learning.py): the quickstart's small tiny Qwen3.5, CLAP with
# its integers zero-padded to 4 digits (fixed_width), every recorded step (train_stride 1, no crops or colour
# jitter), on N demos, images and instruction only (the paper's inputs), 6000 steps, evaluated on init states
# it never saw with VLA-0's temporal ensembling (evaluate --protocol.ensemble 0.5: queried every step, acting on
# the weighted mean of the chunks covering it). On 20 demos it succeeded from 6 / 10 held-out init states
# (docs/learning.md, "The learning benchmark"). Trained on the query steps only (train_stride 8, whole chunks
# executed) the best recipe gave 3 / 10; random crops (0.9) 0 / 10; the robot state in the prompt memorised and
# lost its place off the demos; 40 demos memorised gave 2 and 1 / 10, DART demos 0 / 10. On two layouts of a
# task (benchmarks/bench_layouts.py), twice the steps with random crops (--data.image.crop_scale=0.9) is the try
# that told the layouts apart on held-out init states (docs/learning.md, "Validation tries: choosing the recipe").
# Layered on the quickstart:
#   python -m clap_lightning fit --config configs/quickstart.yaml --config configs/examples/learning_benchmark.yaml
model:
  # the integers zero-padded to 4 digits: a column sits at a fixed distance from its step's start
  representation:
    class_path: clap_lightning.representations.ClapRepresentation
    init_args:
      fixed_width: true
      # no system message: a constant prefix teaches a model trained from scratch nothing, and is a large share of
      # a sample's tokens (docs/learning.md, "Where a training step's time goes")
      system_message: false
  # the loss in one piece and fused AdamW: the quickstart's
  # the quickstart's one cycle, over this run's steps (bench_learning.py sets both to its largest --steps)
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.OneCycleLR
    init_args:
      max_lr: 0.003
      total_steps: 6000
      pct_start: 0.1
data:
  source:
    class_path: clap_lightning.data.SimulatorDemoSource
    init_args:
      root: data/bench_demos
      recording:
        # one layout (the quickstart records two)
        layouts: []
        init_states: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
        # the quickstart's binned replays (bench_learning.py --replay_bins sets it): the demos' actions on the
        # policy's grid, their rendering in two processes
        replay_bins: 1000
  # every recorded step (the quickstart trains on every 8th): a policy queried at every step sees them all
  train_stride: 1
  val_source: null
  val_episodes: 0
  state: false
trainer:
  max_epochs: -1
  max_steps: 6000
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
