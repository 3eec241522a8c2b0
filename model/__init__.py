"""The PyTorch MacFormer model, its losses and training (needs the `train` extra)."""
