"""The learned parts of FSF-Net (PyTorch)."""
