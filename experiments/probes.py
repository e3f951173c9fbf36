"""Probes of issue 16's datasets that need no training (``experiments.archs`` rules (e), (f)):
what SIFT finds in the drift split per input size, and what WODE is made of there."""

from __future__ import annotations

from typing import Any

import numpy as np

from experiments.long import REPO


def detectability(shards: str, sizes: tuple[tuple[int, int], ...]) -> dict[str, Any]:
    """Rule (f): Spearman of SIFT ``e_epi`` (full-size px) with ``misalignment_px`` and with
    ``wode`` over the drift split of ``shards``, per input size."""
    import cv2
    from scipy.stats import spearmanr

    from calq_datagen.geometry.epipolar import epipolar_error
    from calq_datagen.shards import shard_paths
    from calq_datagen.shards.reader import ShardReader

    full_w = 1392  # the synthetic rig's raw width: full-size pixels
    e: dict[tuple[int, int], list[float]] = {size: [] for size in sizes}
    mis: list[float] = []
    wode: list[float] = []
    for path in shard_paths(REPO / shards, "drift"):
        with ShardReader(path) as r:
            labels = r.labels()
            mis += list(labels["misalignment_px"])
            wode += list(labels["wode"])
            for i in range(len(r)):
                left, right = r.pair(i)
                for size in sizes:
                    a = cv2.resize(left, size, interpolation=cv2.INTER_AREA).astype(np.uint8)
                    b = cv2.resize(right, size, interpolation=cv2.INTER_AREA).astype(np.uint8)
                    e[size].append(epipolar_error(a, b).e_epi * full_w / size[0])
    out = {}
    for size, values in e.items():
        v = np.asarray(values)
        ok = np.isfinite(v)
        out["x".join(map(str, size))] = {
            "valid": int(ok.sum()),
            "n": int(v.size),
            "spearman_misalignment": float(spearmanr(v[ok], np.asarray(mis)[ok])[0]),
            "spearman_wode": float(spearmanr(v[ok], np.asarray(wode)[ok])[0]),
        }
    return out


def label_structure(shards: str) -> dict[str, float]:
    """What WODE is made of on the drift split of ``shards``: the share of its terms
    ``|w_i d_i|`` from the translations (median, 10th percentile) and its Spearman with the
    harm labels."""
    from scipy.stats import spearmanr

    from calq_datagen.shards import shard_paths
    from calq_datagen.shards.reader import ShardReader

    cols: dict[str, list[np.ndarray]] = {}
    for path in shard_paths(REPO / shards, "drift"):
        with ShardReader(path) as r:
            for k, v in r.labels().items():
                cols.setdefault(k, []).append(np.asarray(v))
    a = {k: np.concatenate(v) for k, v in cols.items()}
    terms = np.abs(a["weights"] * a["disturbance"])
    share = terms[:, :3].sum(axis=1) / terms.sum(axis=1)
    return {
        "translation_share_median": float(np.median(share)),
        "translation_share_p10": float(np.percentile(share, 10)),
        "spearman_misalignment": float(spearmanr(a["wode"], a["misalignment_px"])[0]),
        "spearman_depth_error": float(spearmanr(a["wode"], a["depth_error"])[0]),
    }
