# Quickstart: a small tiny Qwen3.5-architecture backbone (random weights, built offline) trained with CLAP on
# three demonstrations the scripted expert records in the real LIBERO simulator (recorded once, then cached),
# validated on a fourth and rolled out closed-loop from the three training init states at the end. On a
# 2-core CPU, recording included:
#   python -m clap_lightning fit --config configs/quickstart.yaml
# It memorises the demos' query steps (every 8th step: the observations a chunked policy replaying a demo is
# queried with), with the robot state in the prompt (data.state; not in the paper's recipe, which sees images
# only). The demos are recorded with their actions on the policy's 1000-bin grid (replay_bins), so a model
# that writes them exactly retraces them. val/vision_gap is measured on the held-out demo (≈ 0: three demos
# teach no generalisation to an unseen init state). What it achieves: docs/learning.md, "The quickstart".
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
      horizon: 8
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.003
      weight_decay: 1.0e-10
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
      root: data/simulator_demos
      recording:
        suite: libero_spatial
        task_ids: [0]
        # 0-2 train; 3 is held out (val_episodes): its loss, decoded L1 and vision gap.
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
        selection:
          suites: [libero_spatial]
          task_ids: [0]
          episodes_per_task: 3
        every_n_epochs: 60
        num_workers: 0
        # the demos' camera size; the fast reset (same placements and first frames) for a cheap signal
        protocol:
          camera_size: 128
          hard_reset: false
