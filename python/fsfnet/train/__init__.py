"""Three-stage training of FSF-Net."""
