# The paper's recipe, the part all nine paper configs share: Qwen3.5-0.8B, CLAP (think template + integers), full
# fine-tune, AdamW lr 5e-6 constant, weight decay 1e-10, batch 16 per GPU (8 GPUs with DDP = 128), 17,000 steps
# (one epoch of the four LIBERO suites), bf16, on all demonstrations but the last 2 of each task, which validate
# (data.val_episodes: 0 trains on all of them, as the paper did; data.val_source takes a separate set).
# Data: LIBERO HDF5 folders (README, "Train a paper config on your data"); prompts follow LIBERO's task.language,
# as the standard evaluation does. At the epoch end a LIBERO rollout of a few tasks runs under the standard
# protocol; the comparable 4-suite × 50-episode run is `evaluate` (docs/protocol.md, "Comparable numbers").
# configs/qwen3_5-<size>-<representation>.yaml build on it (their `config:` key) with a size overlay (2b.yaml,
# 4b.yaml) and a representation overlay (vla0.yaml, clap-masked.yaml); layered by hand the same way:
#   python -m clap_lightning fit --config configs/paper/base.yaml --config configs/paper/4b.yaml --config configs/paper/vla0.yaml
# Only what differs from the code's defaults is written here; `--print_config` shows the rest.
model:
  backbone:
    class_path: backbones.Qwen3_5Backbone
    init_args:
      attn_implementation: sdpa
  representation:
    class_path: clap_lightning.representations.ClapRepresentation
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 5.0e-06
      weight_decay: 1.0e-10
data:
  source:
    class_path: clap_lightning.data.LiberoHdf5Source
    init_args:
      files:
        - data/libero/libero_spatial
        - data/libero/libero_object
        - data/libero/libero_goal
        - data/libero/libero_10
  # the last 2 demonstrations of every task validate: val/loss, val/action_l1, val/vision_gap, ...
  val_episodes: 2
  val_per_task: true
  num_workers: 8
trainer:
  precision: bf16-mixed
  max_steps: 17000
  max_epochs: -1
  val_check_interval: 1000
  check_val_every_n_epoch: null
  log_every_n_steps: 20
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "{step}"
        every_n_train_steps: 1000
        save_last: true
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: callbacks.LiberoRolloutCallback
      init_args:
        selection:
          suites: [libero_spatial, libero_object, libero_goal, libero_10]
          task_ids: [0, 5]
          episodes_per_task: 2
        num_workers: 4
        protocol: {}  # the standard protocol (RolloutProtocol's defaults), written out in the saved config
