"""LeRobot v3 datasets: the schema derived from the wire format, and a durable episode writer.

Everything is written through ``lerobot`` itself (``LeRobotDataset.create`` / ``resume`` /
``add_frame`` / ``save_episode`` / ``finalize``), so stock tools read the result with no dwmp
code. Measured choices (lerobot 0.6.1, see benchmarks/RESULTS.md):

- Depth is a uint16 millimetre *image* feature flagged ``is_depth_map``: lossless to 1 mm,
  shown as a depth image by ``lerobot-dataset-viz`` and streamed by Rerun's LeRobot reader.
- Episode metadata (family, split, seed, outcome, ...) is stored as per-frame ``episode.*``
  columns, constant within an episode: of the options lerobot offers, only data columns survive
  ``lerobot-edit-dataset`` delete, split *and* merge. The scene itself is regenerated exactly
  from (family, split, seed, difficulty, scene version), and its primitives are in every frame's
  ``observation.privileged``.
- Ctrl-C / SIGTERM never interrupt a write: collection stops after the episode in progress and
  finalizes (``dwmp_data.signals``); a process killed outright is rolled back to its last
  checkpoint.

One module per job: :mod:`.schema` (what a dwmp dataset is, checks against it; the features
themselves are in :mod:`dwmp_data.features`), :mod:`.patches` (lerobot fast paths, version-gated),
:mod:`.checkpoint` (durability and crash recovery), :mod:`.writer` (the episode writer) and
:mod:`.readers` (parquet readers). Every public name is re-exported here.
"""

from dwmp_data.errors import DatasetError
from dwmp_data.features import DEPTH_KEY, EPISODE_KEYS, META_COLUMNS, dataset_features
from dwmp_data.lerobot_io.checkpoint import (
    CHECKPOINT_FILE,
    SNAPSHOT_DIR,
    clear_checkpoint,
    needs_recovery,
    recover,
    write_checkpoint,
)
from dwmp_data.lerobot_io.patches import _TiffTemplate, batched_image_embedding, lerobot_fast_paths  # noqa: F401
from dwmp_data.lerobot_io.readers import column_numpy, data_files, episode_meta_of, episode_table
from dwmp_data.lerobot_io.schema import ROBOT_TYPE, check_features, check_schema, dataset_dir, depth_shape_of, read_info
from dwmp_data.lerobot_io.writer import EpisodeWriter, WriterStats, _lerobot  # noqa: F401  (tests, benchmarks)

__all__ = [
    "CHECKPOINT_FILE",
    "DEPTH_KEY",
    "EPISODE_KEYS",
    "META_COLUMNS",
    "ROBOT_TYPE",
    "SNAPSHOT_DIR",
    "DatasetError",
    "EpisodeWriter",
    "WriterStats",
    "batched_image_embedding",
    "check_features",
    "check_schema",
    "clear_checkpoint",
    "column_numpy",
    "data_files",
    "dataset_dir",
    "dataset_features",
    "depth_shape_of",
    "episode_meta_of",
    "episode_table",
    "lerobot_fast_paths",
    "needs_recovery",
    "read_info",
    "recover",
    "write_checkpoint",
]
