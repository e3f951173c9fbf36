"""``calq-check``: is this rig's stored calibration still good enough?

The verbs ``check`` (one raw pair, or many up to a decision) and ``monitor`` (a stream, frame
by frame) load, call one library function and print; user errors are one line on stderr and
exit code 2 (:func:`calq_common.cli.run_cli`). Both judge with the geometric estimator
(:mod:`calq_check.rowstream`) when no checkpoint is given; with one, ``monitor --method
network`` judges by the network's running median (:mod:`calq_check.monitor`) and ``check`` by
the network with the estimator beside it on the same frames
(:func:`calq_check.rowstream.with_estimator`).

More verbs register on the same group from their own modules: such a module imports
:data:`cli` and decorates its commands with ``@cli.command()``, using the shared options below
(:func:`tolerance_options`, :func:`rule_of`, :func:`read_calib`, :func:`kind_option`,
:func:`echo_warnings`, :func:`estimator_options`, :data:`PATH`, :data:`DEVICE`, :data:`KINDS`,
:data:`RULE`), and is
named in :data:`VERB_MODULES`, which :func:`main` imports before it runs the group.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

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
VERB_MODULES: tuple[str, ...] = ("calq_check.cli_geometric", "calq_check.cli_eval")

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


def read_calib(path: Path | None) -> StereoCalibration | None:
    """``--calib``: the rig's stored calibration (any calq format), or None when not given."""
    if path is None:
        return None
    from calq_check.frames import read_calibration

    return read_calibration(path)


@contextmanager
def kind_option(option: str) -> Iterator[None]:
    """Within: a :class:`~calq_check.frames.KindNeededError` error names the kind option as
    ``option`` (``check --pairs`` has ``--source``, ``monitor`` ``--kind``)."""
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


def _check_options(single: bool, pairs: Path | None, source, limit, all_pairs) -> None:
    if single == (pairs is not None):
        raise ConfigError("check: give either --left and --right, or --pairs")
    if source is not None and pairs is None:
        raise ConfigError("check: --source needs --pairs")
    if limit is not None and limit < 1:
        raise ConfigError(f"--limit: expected a positive integer, got {limit}")
    if all_pairs and pairs is None:
        raise ConfigError("check: --all needs --pairs")


@cli.command()
@click.option(
    "--checkpoint",
    type=PATH,
    help="A CalQNet checkpoint with sigma (without one the geometric estimator judges alone; "
    "with one it also runs on the same frames).",
)
@click.option(
    "--calib",
    type=PATH,
    help="The rig's stored calibration (any calq format; default: with --pairs the folder's "
    "calibration.json or the source's own, else, with --checkpoint, the trained rig's).",
)
@click.option("--left", type=PATH, help="Raw left image.")
@click.option("--right", type=PATH, help="Raw right image.")
@click.option("--pairs", type=PATH, help="Folder with left/ and right/ (or a source root).")
@click.option("--source", type=KINDS, help="Read --pairs as a frame source of this kind.")
@click.option("--limit", type=int, help="Use the first N pairs of --pairs only.")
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
    calib,
    left,
    right,
    pairs,
    source,
    limit,
    all_pairs,
    as_json,
    device,
    rule,
    reference,
    rectified,
    matcher,
    **tolerances,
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
    _check_options(single, pairs, source, limit, all_pairs)
    cal = read_calib(calib)
    options = StreamOptions(stop_at_decision=not all_pairs, max_frames=limit)
    src = None if single else StreamSource(pairs, source)
    if checkpoint is None:
        method = row_method(reference, rectified, matcher, tolerances)
        _check_rows(method, src, (left, right), cal, options, rule, as_json)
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
        with kind_option("--source"):
            result = check_pairs(p, src, cal, device, how, options, window)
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
        with kind_option("--source"):
            result = check_rows(method, src, cal, options)
    echo_warnings(result.warnings)
    click.echo(format_rows(result, as_json))


@cli.command()
@click.argument("source", type=PATH)
@click.option(
    "--method",
    type=METHODS,
    help="network: a checkpoint's CalQNet (the default with --checkpoint); geometric: the "
    "row estimator (the default without).",
)
@click.option("--checkpoint", type=PATH, help="A checkpoint with sigma (--method network).")
@click.option(
    "--kind",
    type=KINDS,
    help="SOURCE is a frame source of this kind (default: a folder with left/ and right/, "
    "or a ROS bag).",
)
@click.option(
    "--calib",
    type=PATH,
    help="The rig's stored calibration (any calq format; default: the source's own, for a "
    "folder with left/ and right/ its calibration.json, else, with --checkpoint, the trained "
    "rig's).",
)
@click.option("--max-frames", type=int, help="Read at most N frames.")
@click.option(
    "--continuous",
    is_flag=True,
    help="Go on after a decision, starting a new window (Ctrl-C ends with the summary).",
)
@click.option("--device", type=DEVICE, default="cpu", show_default=True)
@click.option("--rule", type=RULE, default="tolerance", show_default=True, help=RULE_HELP)
@click.option(
    "--plot",
    type=PATH,
    help="Write the running estimate per frame, its interval and the tolerance (PNG).",
)
@estimator_options
@tolerance_options
def monitor(
    source,
    method,
    checkpoint,
    kind,
    calib,
    max_frames,
    continuous,
    device,
    rule,
    plot,
    reference,
    rectified,
    matcher,
    **tolerances,
) -> None:
    """Judge a stream of raw pairs frame by frame, stopping at the first decision unless
    --continuous, then a summary. --method geometric: one line per frame with its matches,
    the running misalignment (95 % interval) against the tolerance and the verdict so far;
    --method network: its prediction, the running median +- 1 sigma and the verdict so far."""
    from calq_check.aggregate import StreamOptions
    from calq_check.frames import StreamSource  # not calq_check.monitor's: it imports torch

    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"--max-frames: expected a positive integer, got {max_frames}")
    method = method or ("network" if checkpoint is not None else "geometric")
    options = StreamOptions(continuous=continuous, max_frames=max_frames)
    cal, src = read_calib(calib), StreamSource(source, kind)
    if method == "geometric":
        if checkpoint is not None:
            raise ConfigError("--checkpoint is a network's: give --method network, or leave it out")
        if rule == "paper":
            raise ConfigError("--rule paper judges WODE, a network's label: use --method network")
        _monitor_rows(
            row_method(reference, rectified, matcher, tolerances), src, cal, options, plot
        )
        return
    if checkpoint is None:
        raise ConfigError("--method network needs --checkpoint")
    if reference is not None or rectified or matcher is not None:
        raise ConfigError(
            "--reference, --rectified and --matcher are the estimator's: --method geometric"
        )
    _monitor_network(checkpoint, src, cal, device, rule_of(rule, tolerances), options, plot)


def _echo_stream(
    stream: Iterable[Any],
    log: Any,
    header: Callable[[], None],
    step_text: Callable[[Any], str],
    decision_text: Callable[[Any], str],
    continuous: bool,
    keep: bool,
) -> tuple[list[Any], bool]:
    """Run a monitor's stream (network or rows alike): ``header()`` before the first step, one
    line per step (and the decision's when ``continuous``), each step added to ``log``; Ctrl-C
    ends it. Returns the steps (when ``keep``, for the plot) and whether it was interrupted."""
    steps: list[Any] = []
    try:
        for step in stream:
            if not log.frames:
                header()
            decision = log.add(step)
            if keep:
                steps.append(step)
            click.echo(step_text(step))
            if decision is not None and continuous:
                click.echo(decision_text(decision))
    except KeyboardInterrupt:
        return steps, True
    return steps, False


def _monitor_network(checkpoint, src, cal, device: str, how: Rule, options, plot) -> None:
    """``monitor --method network``: a checkpoint's running median, frame by frame."""
    from calq_check.check import Predictor
    from calq_check.monitor import Stream
    from calq_check.text import StreamLog, decision_line, header_lines, step_line, summary_lines

    p = Predictor.load(checkpoint, device)
    with kind_option("--kind"):
        stream = Stream(p, src, cal, how, options)

    def header() -> None:
        for line in header_lines(p.description, stream.calibration, stream.calibration_from):
            click.echo(line)
        echo_warnings(stream.warnings())

    log = StreamLog()
    steps, interrupted = _echo_stream(
        stream,
        log,
        header,
        lambda step: step_line(step, p.labels),
        decision_line,
        options.continuous,
        plot is not None,
    )
    decide = stream.to_decide(log.last.estimate) if log.last is not None else ()
    for line in summary_lines(log, stream.sigma_basis, interrupted, decide):
        click.echo(line)
    if plot is not None:
        from calq_check.plot import network_series, plot_running

        plot_running(plot, network_series(steps), f"calq-check monitor: {p.description}")
        click.echo(f"plot: {plot}")
    if interrupted:  # the summary so far is printed; Ctrl-C's exit code, as every verb
        raise SystemExit(INTERRUPTED)


def _monitor_rows(method: RowMethod, src, cal, options, plot: Path | None) -> None:
    """``monitor --method geometric``: the estimator over all rows so far, frame by frame."""
    from calq_check.rowstream import RowStream
    from calq_check.rowtext import RowLog, decision_line, step_line, summary_lines
    from calq_check.text import header_lines

    with kind_option("--kind"):
        stream = RowStream(method, src, cal, options)

    def header() -> None:
        for line in header_lines(method.description, stream.calibration, stream.calibration_from):
            click.echo(line)
        echo_warnings(method.ignored())

    log = RowLog()
    steps, interrupted = _echo_stream(
        stream,
        log,
        header,
        lambda step: step_line(step, method.tolerances),
        decision_line,
        options.continuous,
        plot is not None,
    )
    for line in summary_lines(log, method.tolerances, interrupted):
        click.echo(line)
    if plot is not None:
        from calq_check.plot import plot_running, row_series

        series = row_series(steps, method.labels, method.tolerances)
        plot_running(plot, series, f"calq-check monitor: {method.description}")
        click.echo(f"plot: {plot}")
    if interrupted:
        raise SystemExit(INTERRUPTED)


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
