"""``python -m gnc_brax.datasets make ...|info DATASET``: offline datasets made from our own
policies, or described. The file formats (D4RL's HDF5 layout, Minari's folders) are read and
written by ``gnc_brax.records.datasets``; its public names are here too, as before."""
from gnc_brax.records.datasets import (KINDS, Dataset, DatasetError, concatenate,  # noqa: F401
                                       episode_returns, load, normalized_score, save, save_minari,
                                       summary)
