# Quickstart: a small tiny Qwen3.5-architecture backbone (random weights, built offline) trained with CLAP on
# demonstrations the scripted expert records in the real LIBERO simulator (recorded once, then cached): one task
# in two layouts under one instruction (libero_spatial and its LIBERO-PRO swap layout, init states 0-3 of each),
# validated on the last swap demo and rolled out closed-loop from init states 0-2 of both layouts at the end.
# The robot starts in the same pose in both layouts: only the camera tells them apart. On a 2-core CPU,
# recording included:
#   python -m clap_lightning fit --config configs/quickstart.yaml
# It memorises the demos' query steps (every 8th step: the observations a chunked policy replaying a demo is
# queried with), with the robot state in the prompt (data.state; not in the paper's recipe, which sees images
# only). The demos are recorded with their actions on the policy's 1000-bin grid (replay_bins), so a model
# that writes them exactly retraces them. What it achieves: docs/learning.md, "The quickstart".
seed_everything: 0
model:
  backbone:
    class_path: backbones.TinyBackbone
    init_args:
      architecture: qwen3_5
      size: small
  representation:
    class_path: clap_lightning.representations.ClapRepresentation
    init_args:
      # a constant prefix teaches a model trained from scratch nothing (docs/learning.md)
      system_message: false
  # the tiny vocabulary's logits in one piece: no chunks recomputed in the backward
  loss_chunk_size: null
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.003
      weight_decay: 1.0e-10
      fused: true
  # One cycle over the whole run (total_steps left out: the trainer's optimizer steps, 60 epochs of 10 batches
  # on the default demos): warm-up, then annealing to ≈ 0, which takes the training token accuracy to 1.0.
  lr_scheduler:
    class_path: torch.optim.lr_scheduler.OneCycleLR
    init_args:
      max_lr: 0.003
      pct_start: 0.1
  val_generate_batches: 1
data:
  source:
    class_path: clap_lightning.data.SimulatorDemoSource
    init_args:
      root: data/quickstart_demos
      recording:
        suite: libero_spatial
        # the same task with its objects moved (LIBERO-PRO), one instruction for both: only the camera tells
        # the layouts apart at the first query, where the robot starts in the same pose
        layouts: [libero_spatial_swap]
        task_ids: [0]
        # in each layout; the last demo of the swap layout is held out (val_episodes): its loss, decoded L1
        # and vision gap
        init_states: [0, 1, 2, 3]
        camera_size: 128
        # Re-record each demo by executing its actions as the 1000-bin representation writes them: without it
        # the binned chunks leave the robot a fraction of a millimetre off the demo, where the memorised model
        # has never been (docs/learning.md, "Why a memorised policy needs binned replays").
        replay_bins: 1000
        # two processes render the replays (rendering dominates recording)
        num_workers: 2
  val_episodes: 1
  # The observations the policy is queried with when it replays a demo: steps 0, 8, 16, ...
  train_stride: 8
  state: true
  image:
    image_size: 128
    crop_scale: 1.0
    brightness: 0.0
    contrast: 0.0
    saturation: 0.0
    hue: 0.0
  batch_size: 4
  num_workers: 0
  val_max_samples: 16
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 60
  check_val_every_n_epoch: 60
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  default_root_dir: runs/quickstart
  enable_progress_bar: true
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/quickstart/checkpoints
        filename: "{epoch}-{step}"
        every_n_epochs: 60
        save_last: true
        save_top_k: -1
    - class_path: callbacks.LiberoRolloutCallback
      init_args:
        # the training init states 0-2 of both layouts
        selection:
          suites: [libero_spatial, libero_spatial_swap]
          task_ids: [0]
          episodes_per_task: 3
        every_n_epochs: 60
        num_workers: 0
        # the demos' camera size; the fast reset (same placements and first frames) for a cheap signal
        protocol:
          camera_size: 128
          hard_reset: false
