"""Self-supervised learning: losses with window composition, the trainer, validation and the gtsam
training-time consistency check."""
