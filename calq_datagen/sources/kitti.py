"""KITTI raw drives as a frame source.

Layout (``root`` holds date folders, or is one date folder, or one drive folder)::

    root/
        2011_09_26/
            calib_cam_to_cam.txt                      the date's calibration
            2011_09_26_drive_0048_extract/            raw: distorted, unsynced
                image_02/data/0000000005.png ...      left camera (``cameras[0]``)
                image_02/timestamps.txt               one line per frame number
                image_03/data/0000000005.png ...      right camera (``cameras[1]``)
                image_03/timestamps.txt
            2011_09_26_drive_0048_sync/               rectified and synced
                image_02/data/0000000000.png ...
                ...

``_extract`` drives use the raw calibration (``K_0x, D_0x, R_0x, T_0x``), ``_sync`` drives the
rectified one (``P_rect_0x``); see :func:`calq_datagen.formats.load_calibration`. Frames pair by
file name; timestamps come from the left camera's ``timestamps.txt`` (line ``n`` for frame
``n``) as POSIX seconds (UTC), or frame number / 10 Hz when the file is missing.
"""

from __future__ import annotations

import calendar
import fnmatch
import re
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path

from calq_common.errors import ConfigError, SourceError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.sources.base import (
    Entry,
    SequenceLayout,
    SequenceSource,
    read_text_file,
    select_names,
)

CALIB_FILE = "calib_cam_to_cam.txt"
_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_DRIVE = re.compile(
    r"^(?P<base>(?P<date>\d{4}_\d{2}_\d{2})_drive_(?P<num>\d{4}))_(?P<kind>extract|sync)$"
)
VARIANTS = ("extract", "sync")


def parse_timestamp(text: str) -> float:
    """POSIX seconds (UTC) of a KITTI timestamp ``2011-09-26 14:14:10.395138304``.

    Raises:
        ValueError: not in that format.
    """
    text = text.strip()
    whole, _, frac = text.partition(".")
    t = datetime.strptime(whole, "%Y-%m-%d %H:%M:%S")
    if frac and not frac.isdigit():
        raise ValueError(f"bad fraction in {text!r}")
    return calendar.timegm(t.timetuple()) + (int(frac) / 10 ** len(frac) if frac else 0.0)


def read_timestamps(path: Path) -> list[float]:
    """The seconds of every line of a KITTI ``timestamps.txt``.

    Raises:
        SourceError: naming the file and line when a line is not a timestamp.
    """
    out = []
    lines = read_text_file(path).splitlines()
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            out.append(parse_timestamp(line))
        except ValueError as exc:
            raise SourceError(
                f"{path}: line {i}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got {line[:40]!r}"
            ) from exc
    return out


class KittiSource(SequenceSource):
    """Frames of KITTI raw drives (see the module docstring for the layout).

    Args:
        root: a folder of date folders, one date folder, or one drive folder.
        drives: drive names or globs, matched against the folder name
            (``2011_09_26_drive_0048_extract``), the drive without its variant
            (``2011_09_26_drive_0048``) or its number (``0048``); default all.
        cameras: the (left, right) camera numbers, default ``("02", "03")``.
        prefer: ``"extract"`` (raw) or ``"sync"`` (rectified): which variant of a drive to use
            when the selection matches both (unless both are named in full).
        calibration: a calibration (file in any format, or StereoCalibration) to use for every
            drive instead of the date folder's ``calib_cam_to_cam.txt``.
    """

    kind = "kitti"

    def __init__(
        self,
        root: str | Path,
        drives: str | Iterable[str] | None = None,
        cameras: tuple[str, str] | list[str] = ("02", "03"),
        prefer: str = "extract",
        calibration: str | Path | StereoCalibration | None = None,
    ):
        super().__init__(root)
        self.calibration = self._calibration_override(calibration)
        if prefer not in VARIANTS:
            raise ConfigError(f"prefer: expected 'extract' or 'sync', got {prefer!r}")
        cams = tuple(str(c).zfill(2) for c in cameras)
        if len(cams) != 2 or cams[0] == cams[1] or not all(c.isdigit() for c in cams):
            raise ConfigError(
                f"cameras: expected two camera numbers like ('02', '03'), got {cameras!r}"
            )
        self.drives = drives
        self.cameras = cams
        self.prefer = prefer
        self._stamps: dict[Path, list[float] | None] = {}

    def _date_dirs(self) -> list[Path]:
        if _DATE.match(self.root.name) or (self.root / CALIB_FILE).exists():
            return [self.root]
        dates = sorted(p for p in self.root.iterdir() if p.is_dir() and _DATE.match(p.name))
        if not dates:
            raise SourceError(
                f"{self.root}: no KITTI date folder (expected e.g. 2011_09_26/ holding "
                f"{CALIB_FILE} and <date>_drive_NNNN_extract|sync/)"
            )
        return dates

    def _select(self, found: dict[str, Path]) -> list[str]:
        """Drive folder names chosen by ``drives`` and ``prefer``.

        A pattern that matches a folder name but not the drive without its variant (for example
        ``*_sync`` or a full name) selects that variant explicitly. When both variants of a drive
        are selected, the explicit one wins; if both or neither are explicit, both are kept or
        ``prefer`` decides, respectively.
        """
        names = sorted(found)
        parts = {n: m for n in names if (m := _DRIVE.match(n))}  # all match: found by _DRIVE
        explicit: set[str] = set()
        if self.drives is None:
            chosen = set(names)
        else:
            pats = [self.drives] if isinstance(self.drives, str) else list(self.drives)
            chosen = set()
            for pat in pats:
                hit = [
                    n
                    for n in names
                    if any(_glob(a, pat) for a in (n, parts[n]["base"], parts[n]["num"]))
                ]
                if not hit:
                    select_names(names, [pat], "KITTI drive", "drives", self.root)  # raises
                chosen.update(hit)
                explicit.update(
                    n for n in hit if _glob(n, pat) and not _glob(parts[n]["base"], pat)
                )
        out = []
        for n in names:
            if n not in chosen:
                continue
            m = parts[n]
            other = f"{m['base']}_{'sync' if m['kind'] == 'extract' else 'extract'}"
            if other in chosen:
                if (n in explicit) != (other in explicit):
                    keep = n in explicit  # the variant named explicitly wins
                else:
                    keep = n in explicit or m["kind"] == self.prefer  # both named: keep both
                if not keep:
                    continue
            out.append(n)
        return out

    def _layouts(self) -> list[SequenceLayout]:
        found: dict[str, Path] = {}
        if _DRIVE.match(self.root.name):  # the root is one drive folder
            found[self.root.name] = self.root
        else:
            for date in self._date_dirs():
                for p in date.iterdir():
                    if p.is_dir() and _DRIVE.match(p.name):
                        found[p.name] = p
        if not found:
            raise SourceError(
                f"{self.root}: no KITTI drive folder (expected <date>_drive_NNNN_extract or "
                "_sync folders in the date folder)"
            )
        left, right = self.cameras
        layouts = []
        for name in self._select(found):
            drive = found[name]
            calib = self.calibration or self._drive_calibration(drive)
            notes: tuple[str, ...] = ()
            if not (drive / f"image_{left}" / "timestamps.txt").is_file():
                notes = (f"no image_{left}/timestamps.txt: frame number / 10 Hz used",)
            layouts.append(
                SequenceLayout(
                    name=name,
                    left_dir=drive / f"image_{left}" / "data",
                    right_dir=drive / f"image_{right}" / "data",
                    calibration=calib,
                    sides=(f"image_{left}", f"image_{right}"),
                    notes=notes,
                )
            )
        return layouts

    def _drive_calibration(self, drive: Path) -> StereoCalibration:
        """Raw calibration for ``_extract`` drives, the rectified (P_rect) one for ``_sync``."""
        from calq_datagen.formats import load_calibration

        path = drive.parent / CALIB_FILE
        if not path.is_file():
            raise SourceError(f"{path}: missing, expected the KITTI calibration of {drive.name}")
        rectified = drive.name.endswith("_sync")
        return load_calibration(path, format="kitti", cameras=self.cameras, rectified=rectified)

    def _timestamp(self, layout: SequenceLayout, key: object, left: Entry, index: int) -> float:
        path = layout.left_dir.parent / "timestamps.txt"
        if path not in self._stamps:
            self._stamps[path] = read_timestamps(path) if path.is_file() else None
        stamps = self._stamps[path]
        stem = Path(left.name).stem
        if not stem.isdigit():
            if stamps is None:
                return index / 10.0
            raise SourceError(f"{left.path}: expected a frame-number file name like 0000000005.png")
        n = int(stem)
        if stamps is None:
            return n / 10.0
        if n >= len(stamps):
            raise SourceError(f"{path}: has {len(stamps)} lines, none for frame {stem}")
        return stamps[n]


def _glob(name: str, pattern: str) -> bool:
    return fnmatch.fnmatchcase(name, str(pattern))
