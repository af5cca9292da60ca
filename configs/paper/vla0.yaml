# Representation overlay: VLA-0 (bare integers) instead of CLAP's think template.
model:
  representation:
    class_path: clap_lightning.representations.Vla0Representation
