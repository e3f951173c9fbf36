"""The geometry package stays pure: importing it loads no h5py, click, tqdm or file reader."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import REPO_ROOT

FORBIDDEN = (
    "h5py",
    "click",
    "tqdm",
    "torch",
    "calq_common.images",
    "calq_common.cli",
    "calq_datagen.formats",
    "calq_datagen.sources",
    "calq_datagen.shards",
    "calq_datagen.run",
)

_PROBE = """
import json, pkgutil, importlib, sys
import calq_datagen.geometry as g
names = [m.name for m in pkgutil.iter_modules(g.__path__, g.__name__ + ".")]
for name in names:
    importlib.import_module(name)
print(json.dumps({"modules": names, "loaded": sorted(sys.modules)}))
"""


def _probe() -> dict[str, list[str]]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, check=True
    )
    result: dict[str, list[str]] = json.loads(out.stdout)
    return result


def test_geometry_imports_no_io_cli_or_progress_library():
    result = _probe()
    assert "calq_datagen.geometry.rectify" in result["modules"]
    assert "calq_datagen.geometry.mask" in result["modules"]
    loaded = result["loaded"]
    bad = [m for m in loaded if any(m == f or m.startswith(f + ".") for f in FORBIDDEN)]
    assert bad == [], f"the geometry package pulls in {bad}"
