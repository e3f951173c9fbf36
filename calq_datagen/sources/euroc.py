"""EuRoC MAV (ASL format) sequences as a frame source.

Layout (``root`` holds sequence folders, or is one sequence folder, or its ``mav0``)::

    root/
        V1_01_easy/
            mav0/
                cam0/                       left camera
                    data.csv                "#timestamp [ns],filename", one row per image
                    data/1403715274312143104.png ...
                    sensor.yaml             intrinsics, distortion, T_BS
                cam1/                       right camera, same layout
                state_groundtruth_estimate0/data.csv   (optional, not read here)

Pairs are the rows of ``cam0`` and ``cam1`` whose timestamps are equal, or at most
``tolerance_ns`` apart (closest first, each image used once). Without a ``data.csv`` the
``data/`` folder is listed and file stems are read as nanosecond timestamps. The calibration is
read from the two ``sensor.yaml`` (:func:`calq_datagen.formats.load_calibration`).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from pathlib import Path

from calq_common.errors import ConfigError, SourceError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.sources.base import (
    Entry,
    SequenceLayout,
    SequenceSource,
    list_images,
    read_text_file,
    select_names,
)

CAMERAS = ("cam0", "cam1")


def read_data_csv(path: Path) -> dict[int, Entry]:
    """Rows of a EuRoC ``camX/data.csv``: timestamp (ns) -> image entry under ``camX/data``.

    Raises:
        SourceError: naming the file and line when a row is malformed or repeated.
    """
    out: dict[int, Entry] = {}
    folder = path.parent / "data"
    text = read_text_file(path)
    if "\x00" in text:
        raise SourceError(f"{path}: holds a NUL byte, expected 'timestamp_ns,filename' rows")
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not row[0].strip() or row[0].lstrip().startswith("#"):
            continue
        if len(row) < 2 or not row[0].strip().isdigit():
            got = ",".join(row)[:50]
            raise SourceError(
                f"{path}: line {lineno}: expected 'timestamp_ns,filename', got {got!r}"
            )
        ts, name = int(row[0]), row[1].strip()
        if ts in out:
            raise SourceError(f"{path}: line {lineno}: timestamp {ts} appears twice")
        out[ts] = Entry(name, folder / name, ts / 1e9)
    return out


class EurocSource(SequenceSource):
    """Frames of EuRoC ASL sequences (see the module docstring for the layout).

    Args:
        root: a folder of sequences, one sequence folder, or a ``mav0`` folder.
        sequences: names or globs of the sequences (default all).
        tolerance_ns: largest timestamp difference of a pair, nanoseconds (default 0: equal).
        calibration: a calibration (file in any format, or StereoCalibration) to use instead of
            the sequences' ``sensor.yaml``.
    """

    kind = "euroc"

    def __init__(
        self,
        root: str | Path,
        sequences: str | Iterable[str] | None = None,
        tolerance_ns: int = 0,
        calibration: str | Path | StereoCalibration | None = None,
    ):
        super().__init__(root)
        self.calibration = self._calibration_override(calibration)
        try:
            tol = int(tolerance_ns)
        except (TypeError, ValueError):
            tol = -1
        if tol < 0 or tol != tolerance_ns:
            raise ConfigError(
                f"tolerance_ns: expected a non-negative whole number, got {tolerance_ns!r}"
            )
        self.tolerance = tol
        self.sequences = sequences

    def _mav0_dirs(self) -> dict[str, Path]:
        """Sequence name -> its ``mav0`` folder."""
        if self.root.name == "mav0":
            return {self.root.parent.name or "mav0": self.root}
        if (self.root / "mav0").is_dir():
            return {self.root.name: self.root / "mav0"}
        found = {p.name: p / "mav0" for p in sorted(self.root.iterdir()) if (p / "mav0").is_dir()}
        if not found:
            raise SourceError(
                f"{self.root}: no EuRoC sequence (expected <sequence>/mav0/cam0 and cam1 "
                "folders, or the root to be a sequence or mav0 folder)"
            )
        return found

    def _layouts(self) -> list[SequenceLayout]:
        from calq_datagen.formats import load_calibration

        found = self._mav0_dirs()
        names = select_names(list(found), self.sequences, "EuRoC sequence", "sequences", self.root)
        layouts = []
        for name in names:
            mav0 = found[name]
            for cam in CAMERAS:
                if not (mav0 / cam).is_dir():
                    raise SourceError(f"{mav0 / cam}: missing, expected the {cam} folder")
                if self.calibration is None and not (mav0 / cam / "sensor.yaml").is_file():
                    raise SourceError(
                        f"{mav0 / cam / 'sensor.yaml'}: missing, expected the {cam} calibration"
                    )
            calib = self.calibration or load_calibration(mav0, format="euroc")
            notes = tuple(
                f"no {cam}/data.csv: file stems read as timestamps"
                for cam in CAMERAS
                if not (mav0 / cam / "data.csv").is_file()
            )
            layouts.append(
                SequenceLayout(
                    name=name,
                    left_dir=mav0 / "cam0" / "data",
                    right_dir=mav0 / "cam1" / "data",
                    calibration=calib,
                    sides=CAMERAS,
                    notes=notes,
                )
            )
        return layouts

    def _entries(self, layout: SequenceLayout, side: int) -> dict[object, Entry]:
        folder = layout.right_dir if side else layout.left_dir
        index = folder.parent / "data.csv"
        cam = layout.sides[side]
        if index.is_file():
            entries = read_data_csv(index)
            if not entries:
                raise SourceError(f"{index}: no rows, expected one row per {cam} image")
            return {stamp: entry for stamp, entry in entries.items()}
        out: dict[object, Entry] = {}
        for p in list_images(folder, cam):
            if not p.stem.isdigit():
                raise SourceError(
                    f"{p}: without {index.name}, expected file names that are timestamps in ns"
                )
            out[int(p.stem)] = Entry(p.name, p, int(p.stem) / 1e9)
        return out
