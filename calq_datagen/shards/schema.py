"""The format's constants: schema version, splits, dataset names, dtypes and root attributes
(the table is in :mod:`calq_datagen.shards`)."""

from __future__ import annotations

import numpy as np

SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Schema versions the reader reads (1: no rectification, no harm labels, paper geometry)."""
MANIFEST_NAME = "manifest.json"
SPLITS = ("train", "test", "seen", "drift", "sequence")
GEOMETRIES = ("paper", "drift")
COMPRESSIONS = ("none", "lzf", "blosc-lz4")
LIBVER = ("v110", "v110")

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
    "misalignment_px": np.dtype(np.float64),
    "depth_error": np.dtype(np.float64),
    "misalignment_px_exact": np.dtype(np.float64),
    "depth_error_exact": np.dtype(np.float64),
}
RECTIFICATION_SHAPES: dict[str, tuple[int, int]] = {
    "R1": (3, 3),
    "R2": (3, 3),
    "P1": (3, 4),
    "P2": (3, 4),
}
"""Per-sample rectification datasets (float64, ``(N, *shape)``), schema version 2."""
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
