"""torchmix.io: the trajectory dataset format, shared by dataset generation and models.

See :mod:`torchmix.io.format` for the layout and schema. Main entry points:

* :class:`TrajectoryWriter`, :func:`join_split`, :func:`write_metadata` - writing
* :func:`validate` - check a dataset folder and report every problem
* :class:`WindowDataset`, :class:`TrajectoryDataset`, :func:`collate_particles` - training;
  :func:`loader` (a DataLoader with ``collate_fn=collate_particles``: PyTorch's default
  collate cannot batch samples whose particle counts differ)
"""

from .checks import ValidationReport, validate
from .dataset import (
    PARTICLE_FIELDS,
    TrajectoryDataset,
    WindowDataset,
    collate_particles,
    loader,
)
from .format import (
    COMPRESSIONS,
    EMITTER_FEATURES,
    FEATURES,
    FORMAT_NAME,
    FORMAT_VERSION,
    METADATA_KEYS,
    OPTIONAL_FEATURES,
    PARTICLE_TYPES,
    SPLITS,
    TRAJECTORY_ATTRS,
    DatasetFormatError,
    RunningMoments,
    StorageError,
    TrajectoryWriter,
    active_mask,
    atomic_write_text,
    combine_stats,
    decode_attrs,
    get_group,
    join_split,
    load_metadata,
    open_h5,
    open_split,
    pack_split,
    read_trajectory,
    remove_stale_temps,
    trajectory_key,
    trajectory_path,
    write_metadata,
)

__all__ = [
    "COMPRESSIONS", "EMITTER_FEATURES", "FEATURES", "FORMAT_NAME", "FORMAT_VERSION",
    "METADATA_KEYS", "OPTIONAL_FEATURES",
    "PARTICLE_FIELDS", "PARTICLE_TYPES", "SPLITS", "TRAJECTORY_ATTRS", "DatasetFormatError",
    "RunningMoments", "StorageError", "TrajectoryDataset", "TrajectoryWriter", "ValidationReport",
    "WindowDataset", "active_mask", "atomic_write_text", "collate_particles", "combine_stats",
    "decode_attrs",
    "get_group", "join_split", "loader",
    "load_metadata", "open_h5", "open_split", "pack_split", "read_trajectory",
    "remove_stale_temps", "trajectory_key", "trajectory_path", "validate", "write_metadata",
]
