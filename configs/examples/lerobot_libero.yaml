# CLAP on a LeRobot-format LIBERO copy (e.g. HuggingFaceVLA/libero, format v2.1 or v3.0; download it with
# `huggingface-cli download --repo-type dataset <repo> --local-dir data/lerobot/libero` where you have network):
#   python -m clap_lightning fit --config configs/examples/lerobot_libero.yaml
# Orientation belongs to the source: the LeRobot LIBERO copies are stored upright (rotate_180: false), as
# the LIBERO HDF5 reader and the simulator wrapper deliver their frames, so `evaluate` shows this checkpoint
# upright frames too. Check one frame before a long run: the table must be at the bottom of the image.
# Instructions: these copies carry LIBERO's task.language text (instruction: task_language, what
# `evaluate` prompts with by default). The openpi copy names its keys image / wrist_image / actions instead:
# set camera_keys and action_key accordingly. Check its gripper sign convention too
# (ActionUnits.gripper_open / gripper_close).
seed_everything: 0
model:
  backbone:
    class_path: backbones.Qwen3_5Backbone
    init_args:
      size: 0.8B
      attn_implementation: sdpa
  representation:
    class_path: clap_lightning.representations.ClapRepresentation
    init_args:
      mask_p_max: 0.4
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 5.0e-06
      weight_decay: 1.0e-10
data:
  source:
    class_path: clap_lightning.data.lerobot.LeRobotSource
    init_args:
      root: data/lerobot/libero
      camera_keys: [observation.images.image, observation.images.wrist_image]
      action_key: action
      stats_from: data
      rotate_180: false
      instruction: task_language
  val_episodes: 8
  batch_size: 16
  num_workers: 8
trainer:
  accelerator: auto
  precision: bf16-mixed
  max_steps: 17000
  val_check_interval: 1000
  check_val_every_n_epoch: null
  log_every_n_steps: 20
  default_root_dir: runs/lerobot_libero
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
    - class_path: lightning.pytorch.callbacks.RichProgressBar
