"""FastTD3's RL Zoo hyperparameter files (``fasttd3.yml``: CPU-tuned; ``fasttd3_gpu.yml``: paper scale)."""
