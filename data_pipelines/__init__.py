"""Offline dataset generation and conversion (MJX PushT demos, zarr / LeRobot / RLDS / hdf5
importers) into TFDS ArrayRecord datasets with normalisation stats. Library code that the
trainer imports lives in ``uva_jax.data``; this package holds the command-line pipelines."""
