# Representation overlay: CLAP with action masking (p_max 0.4; 40 % of the samples unmasked, the default).
model:
  representation:
    init_args:
      mask_p_max: 0.4
