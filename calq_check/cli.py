"""``calq-check``: is this rig's stored calibration still good enough?

The verbs ``check`` (one raw pair, or many up to a decision; here) and ``monitor`` (a
stream, frame by frame; :mod:`calq_check.cli_monitor`) load, call one library function and
print; user errors are one line on stderr and exit code 2 (:func:`calq_common.cli.run_cli`).
Both judge with the geometric estimator (:mod:`calq_check.rowstream`) when no checkpoint is
given; with one, ``monitor --method network`` judges by the network's running median
(:mod:`calq_check.monitor`) and ``check`` by the network with the estimator beside it on the
same frames (:func:`calq_check.crosscheck.with_estimator`).

More verbs register on the same group from their own modules: such a module imports
:data:`cli` and decorates its commands with ``@cli.command()``, using the shared options below
(:func:`tolerance_options`, :func:`rule_of`, :func:`calibration_options`, :func:`read_calib`,
:func:`kind_option`, :func:`echo_warnings`, :func:`estimator_options`, :data:`PATH`,
:data:`DEVICE`, :data:`KINDS`, :data:`RULE`), and is
named in :data:`VERB_MODULES`, which :func:`main` imports before it runs the group.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from calq_common import cli as common
from calq_common.cli import run_cli
from calq_common.errors import ConfigError, SourceError

if TYPE_CHECKING:
    from calq_check.aggregate import Rule
    from calq_check.rowstream import RowMethod
    from calq_datagen.geometry.calibration import StereoCalibration

F = TypeVar("F", bound=Callable[..., Any])

GROUP_HELP = (
    "Is this rig's stored calibration still good enough? check: one raw pair, or many; "
    "monitor: a stream, frame by frame; judged by the geometric estimator (the rows of the "
    "pairs), or by a network's checkpoint; estimate / reference: the estimator on given pairs; "
    "eval: the estimator on a shard split."
)

# Modules whose import adds verbs to ``cli`` (each does ``@cli.command()``); main imports them.
INTERRUPTED = 130  # the exit code of a verb stopped by Ctrl-C (calq_common.cli.run_cli)
VERB_MODULES: tuple[str, ...] = (
    "calq_check.cli_monitor",
    "calq_check.cli_geometric",
    "calq_check.cli_eval",
)

PATH = click.Path(path_type=Path)
DEVICE = click.Choice(["auto", "cpu", "cuda"])
KINDS = click.Choice(["kitti", "kitti_odometry", "euroc", "folder", "synthetic", "rosbag"])
RULE = click.Choice(["tolerance", "paper"])
METHODS = click.Choice(["network", "geometric"])
MATCHERS = click.Choice(["lk", "sift"])
RULE_HELP = "tolerance: each label against your tolerance; paper: WODE within 2 sigma of 0."

# option name -> (label, what it tolerates): ``--max-misalignment-px`` and so on.
TOLERANCES = {
    "max_misalignment_px": ("misalignment_px", "vertical misalignment, px (default 1.0)"),
    "max_depth_error": ("depth_error", "depth error, a fraction: 0.02 is 2 % (default 0.02)"),
    "max_wode": ("wode", "WODE (default 1.0: every DoF at its d_thr)"),
}


def tolerance_options(f: F) -> F:
    """``--max-misalignment-px``, ``--max-depth-error``, ``--max-wode``: the user's tolerances
    (default: the checkpoint's, from the training config); they reach the command as keyword
    arguments named as in :data:`TOLERANCES` (collect them with ``**tolerances``)."""
    for name, (_, what) in reversed(TOLERANCES.items()):
        flag = "--" + name.replace("_", "-")
        f = click.option(flag, name, type=float, help=f"Tolerated {what}.")(f)
    return f


def tolerances_of(values: Mapping[str, float | None]) -> dict[str, float | None]:
    """The tolerance per label of the options of :func:`tolerance_options` (None: not given)."""
    return {TOLERANCES[k][0]: v for k, v in values.items()}


def rule_of(rule: str, values: Mapping[str, float | None]) -> Rule:
    """The :class:`~calq_check.aggregate.Rule` of ``--rule`` and the tolerance options."""
    from calq_check.aggregate import Rule

    return Rule(rule, tolerances_of(values))


def _formats() -> Sequence[str]:
    from calq_datagen.formats import FORMATS  # numpy: only once main has limited its threads

    return FORMATS


def _units() -> Sequence[str]:
    from calq_datagen.formats import UNITS

    return list(UNITS)


def calibration_options(calib_help: str, required: bool = False) -> Callable[[F], F]:
    """``--calib`` (parameter ``calib_path``) and ``--format --cameras --rectified-calib
    --image-size --units`` (:func:`calq_common.cli.calibration_options`): the stored calibration
    as every calq verb reads one; collect them with :func:`read_calib`."""
    return common.calibration_options(_formats, _units, calib_help, required)


def read_calib(
    calib_path: Path | None,
    fmt: str = "auto",
    cameras: tuple[str, str] | None = None,
    rectified_calib: bool = False,
    image_size: tuple[int, int] | None = None,
    units: str = "m",
) -> StereoCalibration | None:
    """The options of :func:`calibration_options`: the rig's stored calibration (any calq
    format), or None when no ``--calib`` is given."""
    if calib_path is None:
        return None
    from calq_check.frames import read_calibration

    options = dict(
        format=fmt, cameras=cameras, rectified=rectified_calib, image_size=image_size, units=units
    )
    return read_calibration(calib_path, **options)


def calib_of(options: dict[str, Any]) -> StereoCalibration | None:
    """Pop the parameters of :func:`calibration_options` out of a command's keyword
    arguments and read the calibration they name (:func:`read_calib`)."""
    return read_calib(*(options.pop(name) for name in common.CALIBRATION_PARAMS))


@contextmanager
def kind_option(option: str) -> Iterator[None]:
    """Within: a :class:`~calq_check.frames.KindNeededError` error names the kind option as
    ``option`` (``--kind`` in every verb)."""
    from calq_check.frames import KindNeededError

    try:
        yield
    except KindNeededError as exc:
        raise SourceError(exc.message(option)) from None


def echo_warnings(lines: Iterable[str]) -> None:
    """Each line on stderr as ``warning: ...``."""
    for line in lines:
        click.echo(f"warning: {line}", err=True)


@click.group(name="calq-check", help=GROUP_HELP)
@click.version_option(package_name="calq", prog_name="calq-check")
def cli() -> None:
    pass


def estimator_options(f: F) -> F:
    """``--reference``, ``--rectified``, ``--matcher``: how the geometric estimator reads the
    pairs (they reach the command as ``reference``, ``rectified``, ``matcher``)."""
    options = [
        click.option(
            "--reference",
            type=PATH,
            help="A reference of `calq-check reference` (the rig's static row field): the "
            "estimator then reads the yaw and judges the depth error too.",
        ),
        click.option(
            "--rectified",
            is_flag=True,
            help="The images are already rectified with the stored calibration (estimator only).",
        ),
        click.option(
            "--matcher",
            type=MATCHERS,
            help="Row matches: lk (corners tracked left to right, the default) or sift.",
        ),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def row_method(
    reference: Path | None,
    rectified: bool,
    matcher: str | None,
    values: Mapping[str, float | None],
    defaults: Mapping[str, float] | None = None,
) -> RowMethod:
    """The geometric estimator of the options of :func:`estimator_options` and
    :func:`tolerance_options`; ``defaults``: the tolerance per label when none is given (a
    checkpoint's, so that the estimator beside a network judges against the same; else the
    estimator's own)."""
    from calq_check.rowstream import RowMethod, RowSettings, estimator_labels

    given = tolerances_of(values)
    for label, t in (defaults or {}).items():
        if given.get(label) is None and label in estimator_labels(True):
            given[label] = t
    return RowMethod(RowSettings(reference, rectified, matcher or "lk", given))


def _check_options(single: bool, pairs: Path | None, kind, max_frames, all_pairs) -> None:
    if single == (pairs is not None):
        raise ConfigError("check: give either --left and --right, or --pairs")
    if kind is not None and pairs is None:
        raise ConfigError("check: --kind needs --pairs")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"--max-frames: expected a positive integer, got {max_frames}")
    if all_pairs and pairs is None:
        raise ConfigError("check: --all needs --pairs")


@cli.command()
@click.option(
    "--checkpoint",
    type=PATH,
    help="A CalQNet checkpoint with sigma (without one the geometric estimator judges alone; "
    "with one it also runs on the same frames).",
)
@calibration_options(
    "The rig's stored calibration (any calq format; default: with --pairs the folder's "
    "calibration.json or the source's own, else, with --checkpoint, the trained rig's)."
)
@click.option("--left", type=PATH, help="Raw left image.")
@click.option("--right", type=PATH, help="Raw right image.")
@click.option("--pairs", type=PATH, help="Folder with left/ and right/ (or a source root).")
@click.option("--kind", type=KINDS, help="Read --pairs as a frame source of this kind.")
@click.option("--max-frames", type=int, help="Use the first N pairs of --pairs only.")
@click.option(
    "--all", "all_pairs", is_flag=True, help="Judge every pair of --pairs, not up to a decision."
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.option("--device", type=DEVICE, default="cpu", show_default=True)
@click.option("--rule", type=RULE, default="tolerance", show_default=True, help=RULE_HELP)
@estimator_options
@tolerance_options
def check(
    checkpoint,
    left,
    right,
    pairs,
    kind,
    max_frames,
    all_pairs,
    as_json,
    device,
    rule,
    reference,
    rectified,
    matcher,
    **options,
) -> None:
    """Verdict (valid / recalibrate / uncertain) on a raw pair, or over many pairs, stopping
    at the first decision (unless --all). Without --checkpoint the geometric estimator judges:
    the 95 % interval of the measured row misalignment against the tolerance. With one the
    network judges its running median (recalibrate when prediction - 2 sigma exceeds the
    tolerance, valid when prediction + 2 sigma is below it) and the estimator runs on the same
    frames: the network's valid becomes uncertain when the estimator measures more than the
    tolerance."""
    from calq_check.aggregate import StreamOptions
    from calq_check.frames import StreamSource  # not calq_check.monitor's: it imports torch

    single = left is not None or right is not None
    if single and (left is None or right is None):
        raise ConfigError("check: give either --left and --right, or --pairs")
    _check_options(single, pairs, kind, max_frames, all_pairs)
    cal = calib_of(options)
    tolerances = options
    stream = StreamOptions(stop_at_decision=not all_pairs, max_frames=max_frames)
    src = None if single else StreamSource(pairs, kind)
    if checkpoint is None:
        method = row_method(reference, rectified, matcher, tolerances)
        _check_rows(method, src, (left, right), cal, stream, rule, as_json)
        return
    if rectified:
        raise ConfigError(
            "--rectified is the estimator's alone: a checkpoint's network takes raw pairs "
            "(leave --checkpoint out to judge rectified pairs with the estimator)"
        )
    from calq_check.check import Predictor, check_pair
    from calq_check.crosscheck import with_estimator
    from calq_check.monitor import check_pairs
    from calq_check.rowstream import RowWindow
    from calq_check.text import format_check

    p = Predictor.load(checkpoint, device)
    window = RowWindow(row_method(reference, rectified, matcher, tolerances, p.tolerances))
    how = rule_of(rule, tolerances)
    if src is None:
        result = check_pair(p, left, right, cal, device, how, window)
    else:
        with kind_option("--kind"):
            result = check_pairs(p, src, cal, device, how, stream, window)
    result = with_estimator(result, window)
    echo_warnings(result.warnings)
    click.echo(format_check(result, as_json))


def _check_rows(method: RowMethod, src, pair, cal, options, rule: str, as_json: bool) -> None:
    """``check`` without a checkpoint: the geometric estimator on one pair or on ``src``."""
    from calq_check.rowstream import check_row_pair, check_rows
    from calq_check.rowtext import format_rows

    if rule == "paper":
        raise ConfigError("--rule paper judges WODE, a network's label: give --checkpoint")
    if src is None:
        result = check_row_pair(method, pair[0], pair[1], cal)
    else:
        with kind_option("--kind"):
            result = check_rows(method, src, cal, options)
    echo_warnings(result.warnings)
    click.echo(format_rows(result, as_json))


def register() -> None:
    """Import :data:`VERB_MODULES`, whose commands add themselves to :data:`cli`."""
    for name in VERB_MODULES:
        importlib.import_module(name)


# numpy's OpenBLAS threads: one unless the user says otherwise. The estimator's matrices are
# tall and thin (n x 5, n x 19), where a second BLAS thread gains little alone and, on a loaded
# machine or beside the stream's matching thread, oversubscribes the cores: a 77k-match fit took
# 0.99 s with two threads against 0.47 s with one on the 2-core machine under load
# (docs/experiments/estimator_speed.md). Set before numpy is first imported (OpenBLAS reads it
# once); torch's own intra-op threads are not OpenBLAS's and are left alone.
BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1"}


def limit_blas_threads() -> None:
    """:data:`BLAS_THREADS` in the environment where not set, while numpy is not imported."""
    if "numpy" in sys.modules:
        return
    for name, value in BLAS_THREADS.items():
        os.environ.setdefault(name, value)


def main(args: list[str] | None = None) -> None:
    """The ``calq-check`` console script."""
    limit_blas_threads()
    register()
    run_cli(cli, args)


if __name__ == "__main__":
    main()
