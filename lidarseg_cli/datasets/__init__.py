"""Dataset plugins (SemanticKITTI, synthetic), the SemanticKITTI-layout reader and the HDF5 scan cache.

numpy/h5py only: nothing here imports torch (the torch Dataset lives in ``lidarseg_cli.data``).
"""
