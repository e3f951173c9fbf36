"""The format's constants: schema version, splits, dataset names, dtypes, root attributes and
the vocabulary of their values (the table is in :mod:`calq_datagen.shards`).

Every name of the contract lives here. Two are owned by the pure geometry, which may not
import this package (it pulls in h5py), and are re-exported: :data:`HARM_LABELS` (the labels
:mod:`calq_datagen.geometry.harm` computes) and :data:`GEOMETRIES` (the two geometries
:mod:`calq_datagen.geometry.tolerance` computes in)."""

from __future__ import annotations

import numpy as np

from calq_datagen.geometry.harm import DEFAULT_DISPARITIES_PX as DEFAULT_DISPARITIES_PX
from calq_datagen.geometry.harm import HARM_LABELS as HARM_LABELS
from calq_datagen.geometry.tolerance import GEOMETRIES as GEOMETRIES

SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Schema versions the reader reads (1: no rectification, no harm labels, paper geometry)."""
MANIFEST_NAME = "manifest.json"
SPLITS = ("train", "test", "seen", "drift", "sequence")
COMPRESSIONS = ("none", "lzf", "blosc-lz4")
LIBVER = ("v110", "v110")

EXACT_LABELS = tuple(f"{k}_exact" for k in HARM_LABELS)
"""The harm labels over a synthetic scene's own depths (``misalignment_px_exact`` ...)."""
LABELS = ("wode", *HARM_LABELS, "e_epi")
"""The labels a pipeline may ask for (``labels:``), ``wode`` first."""
TRAINABLE_LABELS = ("wode", *HARM_LABELS)
"""The labels a network can regress (they have a value at ``d_thr``); ``e_epi`` is the
baseline, not a target (it is NaN where too few features match)."""
LABEL_NAMES = ("wode", *HARM_LABELS, "e_epi", *EXACT_LABELS)
"""Every per-sample label dataset a shard may hold, in report order (``wode`` first)."""
DEPTH_MODES = ("exact", "sgbm", "folder")
"""Where a drift dataset's depth comes from (``depth:``)."""

IMAGE_DATASETS = ("left", "right")
LABEL_DTYPES: dict[str, np.dtype] = {
    "wode": np.dtype(np.float32),
    "delta": np.dtype(np.float64),
    "disturbance": np.dtype(np.float64),
    "weights": np.dtype(np.float64),
    "crop": np.dtype(np.int32),
    "sample_index": np.dtype(np.int64),
}
LABEL_WIDTHS = {"disturbance": 6, "weights": 6, "crop": 4}
EXTRA_LABEL_DTYPES: dict[str, np.dtype] = {
    "e_epi": np.dtype(np.float64),
    "matches": np.dtype(np.int32),
    **{k: np.dtype(np.float64) for k in (*HARM_LABELS, *EXACT_LABELS)},
}
RECTIFICATION_SHAPES: dict[str, tuple[int, int]] = {
    "R1": (3, 3),
    "R2": (3, 3),
    "P1": (3, 4),
    "P2": (3, 4),
}
"""Per-sample rectification datasets (float64, ``(N, *shape)``), schema version 2."""
SEQUENCE_DATASETS: dict[str, np.dtype] = {
    "sequence_id": np.dtype(np.int32),
    "sequence_pos": np.dtype(np.int32),
}
"""Per-sample datasets ``(N,)`` of the ``sequence`` split: the group and the frame's position
in it."""
SAMPLINGS = ("uniform", "balanced")
"""Values of the ``sampling`` attribute (absent: ``uniform``)."""
JSON_ATTRS = ("labels", "label_thresholds")
"""Root attributes stored as JSON text that :attr:`ShardReader.attrs` decodes."""
REQUIRED_ATTRS = (
    "calibration",
    "d_thr",
    "delta_thr",
    "range_factor",
    "seed",
    "split",
    "output_size",
    "pipeline",
)
