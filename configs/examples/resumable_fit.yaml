# Preemptible jobs: checkpoint every 200 steps (last.ckpt always current) and run the same command to start
# and to resume. `--ckpt_path last` starts from scratch when no checkpoint exists yet, and otherwise
# continues mid-epoch exactly (model, optimizer, scheduler, random states and data position):
#   python -m clap_lightning fit --config configs/qwen3_5-0.8b-clap.yaml \
#       --config configs/examples/resumable_fit.yaml --ckpt_path last
# SIGTERM (a preemption notice) stops the run after its current batch and saves a checkpoint (save_on_exception;
# the exit code is 143); SIGKILL loses the steps since the last checkpoint (every_n_train_steps).
# Keep data.seed, data.batch_size and the number of GPUs unchanged between the runs.
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/resumable/checkpoints
        filename: "{step}"
        every_n_train_steps: 200
        save_last: true
        save_top_k: 3
        monitor: step
        mode: max
        save_on_exception: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: lightning.pytorch.callbacks.RichProgressBar
