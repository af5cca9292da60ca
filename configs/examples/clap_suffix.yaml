# The causal-order control of CLAP: the same integers first, the same description after them
# (ClapSuffixRepresentation). Layered on any training config, e.g.
#   python -m clap_lightning fit --config configs/qwen3_5-0.8b-clap.yaml --config configs/examples/clap_suffix.yaml
#   python -m clap_lightning fit --config configs/quickstart.yaml --config configs/examples/clap_suffix.yaml
# The quickstart names its own checkpoint folder (runs/quickstart/checkpoints): a second run there keeps the
# first run's files and writes its own beside them with a version suffix (last-v1.ckpt).
# Compare two evaluations episode by episode with `compare --a A.json --b B.json`.
model:
  representation:
    class_path: clap_lightning.representations.ClapSuffixRepresentation
trainer:
  default_root_dir: runs/clap_suffix
