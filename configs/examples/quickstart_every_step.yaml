# The learning benchmark's recipe (configs/examples/learning_benchmark.yaml: every recorded step, integers
# zero-padded, images and instruction only) on the quickstart's four demos, for 3000 steps: a policy meant to be
# queried at every step (temporal ensembling), what `bench --stride 1` measures fast decoding on
# (docs/performance.md). Layered on both:
#   python -m clap_lightning fit --config configs/quickstart.yaml \
#     --config configs/examples/learning_benchmark.yaml --config configs/examples/quickstart_every_step.yaml
model:
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.OneCycleLR
    init_args:
      max_lr: 0.003
      total_steps: 3000
      pct_start: 0.1
data:
  source:
    class_path: clap_lightning.data.SimulatorDemoSource
    init_args:
      root: data/simulator_demos
      recording:
        init_states: [0, 1, 2, 3]
trainer:
  max_steps: 3000
  default_root_dir: runs/quickstart_every_step
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/quickstart_every_step/checkpoints
        filename: "{step}"
        save_last: true
