"""Task networks: the store of pre-trained task models, the backbones with shipped weights, saved programs."""
