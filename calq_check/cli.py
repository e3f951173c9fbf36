"""``calq-check``: is this rig's stored calibration still good enough?

The verbs ``check`` (one raw pair, or the running median over many) and ``monitor`` (a stream,
frame by frame) load, call one library function and print; user errors are one line on
stderr and exit code 2 (:func:`calq_common.cli.run_cli`).

More verbs register on the same group from their own modules: such a module imports
:data:`cli` and decorates its commands with ``@cli.command()``, using the shared options below
(:func:`tolerance_options`, :func:`rule_of`, :func:`read_calib`, :func:`kind_option`,
:func:`echo_warnings`, :data:`PATH`, :data:`DEVICE`, :data:`KINDS`, :data:`RULE`), and is
named in :data:`VERB_MODULES`, which :func:`main` imports before it runs the group.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from calq_common.cli import run_cli
from calq_common.errors import ConfigError, SourceError

if TYPE_CHECKING:
    from calq_check.aggregate import Rule
    from calq_datagen.geometry.calibration import StereoCalibration

F = TypeVar("F", bound=Callable[..., Any])

GROUP_HELP = (
    "Is this rig's stored calibration still good enough? check: one raw pair, or the running "
    "median over many; monitor: a stream, frame by frame."
)

# Modules whose import adds verbs to ``cli`` (each does ``@cli.command()``); main imports them.
VERB_MODULES: tuple[str, ...] = ("calq_check.cli_geometric",)

PATH = click.Path(path_type=Path)
DEVICE = click.Choice(["auto", "cpu", "cuda"])
KINDS = click.Choice(["kitti", "euroc", "folder", "synthetic", "rosbag"])
RULE = click.Choice(["tolerance", "paper"])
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


@cli.command()
@click.option("--checkpoint", required=True, type=PATH, help="A checkpoint with sigma.")
@click.option(
    "--calib",
    type=PATH,
    help="The rig's stored calibration (any calq format; default: with --pairs the folder's "
    "calibration.json or the source's own, else the trained rig's).",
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
    **tolerances,
) -> None:
    """Verdict (valid / recalibrate / uncertain) on a raw pair, or on the running median over
    many pairs, stopping at the first decision (unless --all): recalibrate when prediction -
    2 sigma exceeds the tolerance, valid when prediction + 2 sigma is below it."""
    from calq_check.aggregate import StreamOptions
    from calq_check.check import check_pair
    from calq_check.monitor import StreamSource, check_pairs
    from calq_check.text import format_check

    single = left is not None or right is not None
    if single == (pairs is not None) or (single and (left is None or right is None)):
        raise ConfigError("check: give either --left and --right, or --pairs")
    if source is not None and pairs is None:
        raise ConfigError("check: --source needs --pairs")
    if limit is not None and limit < 1:
        raise ConfigError(f"--limit: expected a positive integer, got {limit}")
    if all_pairs and pairs is None:
        raise ConfigError("check: --all needs --pairs")
    cal = read_calib(calib)
    how = rule_of(rule, tolerances)
    if single:
        result = check_pair(checkpoint, left, right, cal, device, how)
    else:
        options = StreamOptions(stop_at_decision=not all_pairs, max_frames=limit)
        with kind_option("--source"):
            result = check_pairs(checkpoint, StreamSource(pairs, source), cal, device, how, options)
    echo_warnings(result.warnings)
    click.echo(format_check(result, as_json))


@cli.command()
@click.argument("source", type=PATH)
@click.option("--checkpoint", required=True, type=PATH, help="A checkpoint with sigma.")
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
    "folder with left/ and right/ its calibration.json, else the trained rig's).",
)
@click.option("--max-frames", type=int, help="Read at most N frames.")
@click.option(
    "--continuous",
    is_flag=True,
    help="Go on after a decision, starting a new window (Ctrl-C ends with the summary).",
)
@click.option("--device", type=DEVICE, default="cpu", show_default=True)
@click.option("--rule", type=RULE, default="tolerance", show_default=True, help=RULE_HELP)
@tolerance_options
def monitor(
    source, checkpoint, kind, calib, max_frames, continuous, device, rule, **tolerances
) -> None:
    """Judge a stream of raw pairs frame by frame: one line per frame (its prediction, the
    running median +- 1 sigma, the verdict so far), stopping at the first decision unless
    --continuous, then a summary."""
    from calq_check.aggregate import StreamOptions
    from calq_check.check import Predictor
    from calq_check.monitor import Stream, StreamSource
    from calq_check.text import StreamLog, decision_line, header_lines, step_line, summary_lines

    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"--max-frames: expected a positive integer, got {max_frames}")
    cal = read_calib(calib)
    p = Predictor.load(checkpoint, device)
    options = StreamOptions(continuous=continuous, max_frames=max_frames)
    with kind_option("--kind"):
        stream = Stream(p, StreamSource(source, kind), cal, rule_of(rule, tolerances), options)
    log, interrupted = StreamLog(), False
    try:
        for step in stream:
            if not log.frames:
                for line in header_lines(
                    p.description, stream.calibration, stream.calibration_from
                ):
                    click.echo(line)
                echo_warnings(stream.warnings())
            decision = log.add(step)
            click.echo(step_line(step, p.labels))
            if decision is not None and continuous:
                click.echo(decision_line(decision))
    except KeyboardInterrupt:
        interrupted = True
    decide = stream.to_decide(log.last.estimate) if log.last is not None else ()
    for line in summary_lines(log, stream.sigma_basis, interrupted, decide):
        click.echo(line)


def register() -> None:
    """Import :data:`VERB_MODULES`, whose commands add themselves to :data:`cli`."""
    for name in VERB_MODULES:
        importlib.import_module(name)


def main(args: list[str] | None = None) -> None:
    """The ``calq-check`` console script."""
    register()
    run_cli(cli, args)


if __name__ == "__main__":
    main()
