"""What the benchmark sections share: the paths of the real data, the output sizes, the timing
rule and the pipeline loader."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from calq_datagen.run.config import PipelineConfig

REPO = Path(__file__).resolve().parents[1]
SHARED = (REPO / ".." / "shared" / "data").resolve()
KITTI_ROOT = SHARED / "kitti"
COMPARE_RESULTS = REPO / "bench" / "compare_results.json"
LAST_RESULTS = REPO / "bench" / "last_results.json"
FULL = (1392, 512)
SIZES = {"full": FULL, "half": (696, 256), "quarter": (348, 128)}

# One section: (quick, scratch folder) -> its results, as stored in bench/last_results.json.
Section = Callable[[bool, Path], dict[str, Any]]


def best_of(fn: Callable[[], float], repeats: int = 3) -> float:
    """The fastest of ``repeats`` timings of ``fn`` (seconds); the least disturbed run."""
    return min(fn() for _ in range(repeats))


def pipeline_config(name: str, data_root: Path | None, **overrides: Any) -> PipelineConfig:
    """The pipeline ``name`` (in pipelines/) with ``overrides`` applied."""
    from calq_datagen.run.config import load_config

    return load_config(name, data_root=data_root, overrides=overrides)
