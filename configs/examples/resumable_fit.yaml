# Preemptible jobs: the same command starts and resumes. `--ckpt_path last` starts from scratch when no checkpoint
# exists yet, and otherwise continues mid-epoch exactly (model, optimizer, scheduler, random states and data
# position):
#   python -m clap_lightning fit --config configs/qwen3_5-0.8b-clap.yaml \
#       --config configs/examples/resumable_fit.yaml --ckpt_path last
# It appends (`callbacks+:`) one ModelCheckpoint to the base config's callbacks, which all stay (its checkpoints,
# its rollout, ...): every 200 steps into runs/resumable/checkpoints, last.ckpt always current, the 3 latest kept.
# Give each job its own folder with an option after this file (a trainer.callbacks option sets the last callback,
# this one): --trainer.callbacks.init_args.dirpath=runs/<job>/resumable.
# SIGTERM (a preemption notice) stops the run after its current batch and saves a checkpoint (save_on_exception;
# the exit code is 143); SIGKILL loses the steps since the last checkpoint (every_n_train_steps).
# Keep data.seed, data.batch_size and the number of GPUs unchanged between the runs.
trainer:
  callbacks+:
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
