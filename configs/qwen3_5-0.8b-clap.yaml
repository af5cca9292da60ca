# Qwen3.5-0.8B, CLAP (think template + integers): the paper's recipe, configs/paper/base.yaml (what the nine paper
# configs share), then this file's keys.
#   python -m clap_lightning fit --config configs/qwen3_5-0.8b-clap.yaml
config: [paper/base.yaml]
trainer:
  default_root_dir: runs/qwen3_5-0.8b-clap
