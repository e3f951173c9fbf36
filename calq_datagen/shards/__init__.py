"""The shard schema: the one owner of calq's HDF5 format.

Modules: ``schema`` (the constants below and the vocabulary of their values), ``writer``
(:class:`ShardWriter`, :class:`SampleRecord`, :class:`ShardLayout`), ``reader``
(:class:`ShardReader`, :func:`shard_paths`), ``info`` (:class:`DatasetInfo`, the one decoding of
the root attributes), ``verify`` (:func:`verify_shard`, :func:`verify_dataset`,
:func:`verify_splits`) and ``manifest`` (``manifest.json``, checksums, shard names); their public
names are here.

Layout of a dataset folder::

    OUT/
      manifest.json               config, config hash, every shard, totals (written last)
      train/shard-00000.h5        one HDF5 file per contiguous range of global sample indices
      test/shard-00000.h5
      seen/shard-00000.h5
      drift/shard-00000.h5        the drifted-rig test split (synthetic source, when configured)
      sequence/shard-00000.h5     runs of consecutive unseen frames sharing one drift (synthetic)

Datasets of a shard with ``N`` samples of ``(H, W, C)`` images (``C = 1`` for grayscale):

=====================  =======  ==================================================================
name                   dtype    shape and meaning
=====================  =======  ==================================================================
left, right            uint8    (N, H, W, C) rectified, cropped, resized pair; one chunk per sample
wode                   float32  (N,) the label, ``delta / delta_thr``
delta                  float64  (N,) WODE before normalisation
disturbance            float64  (N, 6) ``(x, y, z, alpha, beta, gamma)``, metres, radians
weights                float64  (N, 6) per-DoF WODE weights ``w_i(d_i)``, radians
crop                   int32    (N, 4) ``(x, y, w, h)`` in the full-size rectified image
frame                  UTF-8    (N,) frame id of the source frame
sample_index           int64    (N,) global sample index (the disturbance seed)
R1, R2                 float64  (N, 3, 3) v2: rectifying rotations the sample was made with
P1, P2                 float64  (N, 3, 4) v2: rectified projections the sample was made with
                                (paper geometry: the disturbed calibration's)
misalignment_px        float64  (N,) v2, when in ``labels``: RMS vertical misalignment, full-size
                                rectified pixels (method section 10)
depth_error            float64  (N,) v2, when in ``labels``: median relative depth error
misalignment_px_exact  float64  (N,) v2, synthetic source with the harm labels: the same over
depth_error_exact               the rendered depths at the label grid (NaN: no depth)
e_epi                  float64  (N,) optional: epipolar error, pixels (NaN: too few matches)
matches                int32    (N,) optional: SIFT matches behind ``e_epi``
sequence_id            int32    (N,) ``sequence`` split only: the group (one drift), unique in
                                the split
sequence_pos           int32    (N,) ``sequence`` split only: the frame's position in its group,
                                0..K-1 (:meth:`ShardReader.sequence` reads both)
=====================  =======  ==================================================================

Root attributes: ``schema_version`` (int), ``calibration`` (JSON of the true calibration),
``d_thr`` (6 floats), ``delta_thr``, ``range_factor``, ``seed``, ``split``, ``output_size``
(``[w, h]``), ``pipeline`` (the resolved config as JSON), ``calq_version``; version 2 adds
``geometry`` (``"paper"`` | ``"drift"``), ``labels`` (JSON list of the label datasets, ``wode``
first), ``label_thresholds`` (JSON ``{label: value at d = +d_thr in every DoF}`` in the dataset's
geometry; ``wode`` 1.0) and ``disparities_px`` (the harm labels' disparities); drift datasets
also ``drift_crop`` (``[x, y, w, h]``). A dataset of ``sampling: balanced`` also has
``sampling`` (``"balanced"``; the reader gives ``"uniform"`` where it is absent, so that uniform
datasets stay byte-identical to those made before the key) and ``label_high`` (the top of the
primary label's flat range, its value at ``d = +range_factor d_thr``).

Version 1 shards (no rectification, no harm labels) still read: :class:`ShardReader` gives them
``geometry`` ``"paper"``, ``label_thresholds`` ``{"wode": 1.0}`` and an empty
:meth:`ShardReader.rectification`. The manifest reader accepts both versions; a resumed run
regenerates the shards of an older version (the version enters every shard's fingerprint).

Files are reproducible byte for byte: no timestamps (``track_times=False``), a fixed HDF5
``libver``, attributes written in sorted order, label datasets written once at the end. A
shard is written under ``<name>.tmp-<pid>``, fsynced, checksummed and renamed into place, so
a final name never holds a half-written file.
"""

from calq_datagen.shards.info import DatasetInfo
from calq_datagen.shards.manifest import (
    manifest_path,
    read_manifest,
    sha256_file,
    shard_name,
    write_manifest,
    write_text,
)
from calq_datagen.shards.reader import ShardReader, StoredDataset, iter_readers, shard_paths
from calq_datagen.shards.schema import (
    COMPRESSIONS,
    DEFAULT_DISPARITIES_PX,
    DEPTH_MODES,
    EXACT_LABELS,
    EXTRA_LABEL_DTYPES,
    GEOMETRIES,
    HARM_LABELS,
    IMAGE_DATASETS,
    LABEL_DTYPES,
    LABEL_NAMES,
    LABEL_WIDTHS,
    LABELS,
    MANIFEST_NAME,
    READABLE_VERSIONS,
    RECTIFICATION_SHAPES,
    REQUIRED_ATTRS,
    SAMPLINGS,
    SCHEMA_VERSION,
    SEQUENCE_DATASETS,
    SPLITS,
    TRAINABLE_LABELS,
)
from calq_datagen.shards.verify import VerifyResult, verify_dataset, verify_shard, verify_splits
from calq_datagen.shards.writer import SampleRecord, ShardLayout, ShardWriter

__all__ = [
    "COMPRESSIONS",
    "DEFAULT_DISPARITIES_PX",
    "DEPTH_MODES",
    "EXACT_LABELS",
    "EXTRA_LABEL_DTYPES",
    "GEOMETRIES",
    "HARM_LABELS",
    "IMAGE_DATASETS",
    "LABELS",
    "LABEL_DTYPES",
    "LABEL_NAMES",
    "LABEL_WIDTHS",
    "MANIFEST_NAME",
    "READABLE_VERSIONS",
    "RECTIFICATION_SHAPES",
    "REQUIRED_ATTRS",
    "SAMPLINGS",
    "SCHEMA_VERSION",
    "SEQUENCE_DATASETS",
    "SPLITS",
    "TRAINABLE_LABELS",
    "DatasetInfo",
    "SampleRecord",
    "ShardLayout",
    "ShardReader",
    "ShardWriter",
    "StoredDataset",
    "VerifyResult",
    "iter_readers",
    "manifest_path",
    "read_manifest",
    "sha256_file",
    "shard_name",
    "shard_paths",
    "verify_dataset",
    "verify_shard",
    "verify_splits",
    "write_manifest",
    "write_text",
]
