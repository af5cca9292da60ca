# Qwen3.5-4B, CLAP with action masking (p_max 0.4, 40 % unmasked), the paper's recipe: full fine-tune, AdamW lr 5e-6 constant,
# weight decay 1e-10, batch 16 per GPU (8 GPUs with DDP = 128), 17,000 steps (one epoch of the four
# LIBERO suites), bf16, on all demonstrations but the last 2 of each task, which validate (data.val_episodes: 0
# trains on all of them, as the paper did; data.val_source takes a separate set).
# Data: LIBERO HDF5 folders (README, "Train a paper config on your data"); prompts follow LIBERO's
# task.language (instruction: task_language), as the standard evaluation does. At the epoch end a LIBERO
# rollout of a few tasks runs; the comparable 4-suite × 50-episode run is `evaluate` (docs/protocol.md,
# "Comparable numbers").
#   python -m clap_lightning fit --config configs/qwen3_5-4b-clap-masked.yaml
seed_everything: 0
model:
  backbone:
    class_path: backbones.Qwen3_5Backbone
    init_args:
      size: 4B
      dtype: float32
      attn_implementation: sdpa
      gradient_checkpointing: true
  representation:
    class_path: clap_lightning.representations.ClapRepresentation
    init_args:
      horizon: 8
      mask_p_max: 0.4
      unmasked_prob: 0.4
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 5.0e-06
      weight_decay: 1.0e-10
  val_generate_batches: 1
data:
  source:
    class_path: clap_lightning.data.LiberoHdf5Source
    init_args:
      files:
        - data/libero/libero_spatial
        - data/libero/libero_object
        - data/libero/libero_goal
        - data/libero/libero_10
      instruction: task_language
  # the last 2 demonstrations of every task validate: val/loss, val/action_l1, val/vision_gap, ...
  val_episodes: 2
  val_per_task: true
  batch_size: 16
  num_workers: 8
  val_max_samples: 256
trainer:
  accelerator: auto
  devices: auto
  strategy: auto
  precision: bf16-mixed
  max_steps: 17000
  max_epochs: -1
  val_check_interval: 1000
  check_val_every_n_epoch: null
  log_every_n_steps: 20
  gradient_clip_val: null
  default_root_dir: runs/qwen3_5-4b-clap-masked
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
        every_n_epochs: 1
        num_workers: 4
        protocol:
          camera_size: 256
