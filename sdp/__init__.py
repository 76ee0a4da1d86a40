"""Sparse Diffusion Policy: a pure ML library (torch, numpy, h5py, safetensors).

Nothing in here imports fastapi, sqlalchemy or celery, so everything runs in a notebook.
"""

__version__ = "0.1.0"
