"""Sparse Diffusion Policy: a pure ML library (torch, numpy, h5py, safetensors).

Nothing in here imports fastapi, sqlalchemy or celery, so everything runs in a notebook.
"""

__version__ = "0.1.0"


def load_bundle(path, seed: int = 0):  # noqa: ANN001, ANN201 - re-exported for `sdp.load_bundle(path)`
    """Load an exported task bundle and return a callable policy (see sdp.bundle)."""
    from sdp.bundle import load_bundle as _load

    return _load(path, seed)
