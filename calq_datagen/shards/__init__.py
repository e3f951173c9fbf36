"""The shard schema: the one owner of calq's HDF5 format.

Modules: ``schema`` (the constants below), ``writer`` (:class:`ShardWriter`, :class:`SampleRecord`,
:class:`ShardLayout`), ``reader`` (:class:`ShardReader`, :func:`check_shard`, :func:`shard_paths`)
and ``manifest`` (``manifest.json``, checksums, shard names); their public names are here.

Layout of a dataset folder::

    OUT/
      manifest.json               config, config hash, every shard, totals (written last)
      train/shard-00000.h5        one HDF5 file per contiguous range of global sample indices
      test/shard-00000.h5
      seen/shard-00000.h5

Datasets of a shard with ``N`` samples of ``(H, W, C)`` images (``C = 1`` for grayscale):

==============  ===========  =========================================================
name            dtype        shape and meaning
==============  ===========  =========================================================
left, right     uint8        (N, H, W, C) rectified, cropped, resized pair; one chunk
                             per sample
wode            float32      (N,) the label, ``delta / delta_thr``
delta           float64      (N,) WODE before normalisation
disturbance     float64      (N, 6) ``(x, y, z, alpha, beta, gamma)``, metres, radians
weights         float64      (N, 6) per-DoF WODE weights ``w_i(d_i)``, radians
crop            int32        (N, 4) ``(x, y, w, h)`` in the full-size rectified image
frame           UTF-8 str    (N,) frame id of the source frame
sample_index    int64        (N,) global sample index (the disturbance seed)
e_epi           float64      (N,) optional: epipolar error, pixels (NaN: too few matches)
matches         int32        (N,) optional: SIFT matches behind ``e_epi``
==============  ===========  =========================================================

Root attributes: ``schema_version`` (int), ``calibration`` (JSON of the true calibration),
``d_thr`` (6 floats), ``delta_thr``, ``range_factor``, ``seed``, ``split``, ``output_size``
(``[w, h]``), ``pipeline`` (the resolved config as JSON), ``calq_version``.

Files are reproducible byte for byte: no timestamps (``track_times=False``), a fixed HDF5
``libver``, attributes written in sorted order, label datasets written once at the end. A
shard is written under ``<name>.tmp-<pid>``, fsynced, checksummed and renamed into place, so
a final name never holds a half-written file.
"""

from calq_datagen.shards.manifest import (
    manifest_path,
    read_manifest,
    sha256_file,
    shard_name,
    write_manifest,
    write_text,
)
from calq_datagen.shards.reader import ShardReader, check_shard, iter_readers, shard_paths
from calq_datagen.shards.schema import (
    COMPRESSIONS,
    EXTRA_LABEL_DTYPES,
    IMAGE_DATASETS,
    LABEL_DTYPES,
    LABEL_WIDTHS,
    MANIFEST_NAME,
    REQUIRED_ATTRS,
    SCHEMA_VERSION,
    SPLITS,
)
from calq_datagen.shards.writer import SampleRecord, ShardLayout, ShardWriter

__all__ = [
    "COMPRESSIONS",
    "EXTRA_LABEL_DTYPES",
    "IMAGE_DATASETS",
    "LABEL_DTYPES",
    "LABEL_WIDTHS",
    "MANIFEST_NAME",
    "REQUIRED_ATTRS",
    "SCHEMA_VERSION",
    "SPLITS",
    "SampleRecord",
    "ShardLayout",
    "ShardReader",
    "ShardWriter",
    "check_shard",
    "iter_readers",
    "manifest_path",
    "read_manifest",
    "sha256_file",
    "shard_name",
    "shard_paths",
    "write_manifest",
    "write_text",
]
