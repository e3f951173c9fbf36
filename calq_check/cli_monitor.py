"""``calq-check monitor``: judge a stream of raw pairs frame by frame.

With the geometric estimator (:class:`calq_check.rowstream.RowStream`) or a checkpoint's
network (:class:`calq_check.monitor.Stream`): one line per frame and a summary (or one JSON
object with ``--json``); Ctrl-C ends the stream with the summary so far. The verb adds itself
to :data:`calq_check.cli.cli` on import (named in :data:`calq_check.cli.VERB_MODULES`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from calq_check.cli import (
    DEVICE,
    INTERRUPTED,
    KINDS,
    METHODS,
    PATH,
    RULE,
    RULE_HELP,
    calib_of,
    calibration_options,
    cli,
    echo_warnings,
    estimator_options,
    kind_option,
    row_method,
    rule_of,
    tolerance_options,
)
from calq_common.errors import ConfigError

if TYPE_CHECKING:
    from calq_check.aggregate import Rule
    from calq_check.rowstream import RowMethod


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
@calibration_options(
    "The rig's stored calibration (any calq format; default: the source's own, for a "
    "folder with left/ and right/ its calibration.json, else, with --checkpoint, the trained "
    "rig's)."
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
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print one JSON object at the end (frames, decisions, verdict) instead of the lines.",
)
@estimator_options
@tolerance_options
def monitor(
    source,
    method,
    checkpoint,
    kind,
    max_frames,
    continuous,
    device,
    rule,
    plot,
    as_json,
    reference,
    rectified,
    matcher,
    **options,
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
    cal, src = calib_of(options), StreamSource(source, kind)
    tolerances = options
    stream = StreamOptions(continuous=continuous, max_frames=max_frames)
    out = _Output(plot, as_json)
    if method == "geometric":
        if checkpoint is not None:
            raise ConfigError("--checkpoint is a network's: give --method network, or leave it out")
        if rule == "paper":
            raise ConfigError("--rule paper judges WODE, a network's label: use --method network")
        _monitor_rows(row_method(reference, rectified, matcher, tolerances), src, cal, stream, out)
        return
    if checkpoint is None:
        raise ConfigError("--method network needs --checkpoint")
    if reference is not None or rectified or matcher is not None:
        raise ConfigError(
            "--reference, --rectified and --matcher are the estimator's: --method geometric"
        )
    _monitor_network(checkpoint, src, cal, device, rule_of(rule, tolerances), stream, out)


@dataclass(frozen=True)
class _Output:
    """What ``monitor`` writes besides its lines: a plot, and JSON instead of the lines."""

    plot: Path | None = None
    as_json: bool = False


def _stream_record(log: Any, description: str, interrupted: bool) -> dict[str, Any]:
    """``monitor --json``'s object: frames read, the decisions kept, the verdict so far."""
    fields = ("verdict", "first", "last", "first_name", "last_name")
    last = log.last.estimate if log.last is not None else None
    return {
        "method": description,
        "frames": log.frames,
        "decisions": [{k: getattr(d, k) for k in fields} for d in log.decisions],
        "verdicts": dict(log.counts),
        "verdict": last.verdict if last is not None else None,
        "interrupted": interrupted,
    }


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
    ends it; an empty text is not printed. Returns the steps (when ``keep``, for the plot) and
    whether it was interrupted."""
    steps: list[Any] = []
    try:
        for step in stream:
            if not log.frames:
                header()
            decision = log.add(step)
            if keep:
                steps.append(step)
            if text := step_text(step):
                click.echo(text)
            if decision is not None and continuous and (text := decision_text(decision)):
                click.echo(text)
    except KeyboardInterrupt:
        return steps, True
    return steps, False


def _monitor_network(checkpoint, src, cal, device: str, how: Rule, options, out: _Output) -> None:
    """``monitor --method network``: a checkpoint's running median, frame by frame."""
    from calq_check.check import Predictor
    from calq_check.monitor import Stream
    from calq_check.text import StreamLog, decision_line, header_lines, step_line, summary_lines

    p = Predictor.load(checkpoint, device)
    with kind_option("--kind"):
        stream = Stream(p, src, cal, how, options)

    def header() -> None:
        if not out.as_json:
            for line in header_lines(p.description, stream.calibration, stream.calibration_from):
                click.echo(line)
        echo_warnings(stream.warnings())

    log = StreamLog()
    steps, interrupted = _echo_stream(
        stream,
        log,
        header,
        lambda step: "" if out.as_json else step_line(step, p.labels),
        lambda d: "" if out.as_json else decision_line(d),
        options.continuous,
        out.plot is not None,
    )
    if out.plot is not None:
        from calq_check.plot import network_series, plot_running

        plot_running(out.plot, network_series(steps), f"calq-check monitor: {p.description}")
    if out.as_json:
        record = _stream_record(log, p.description, interrupted)
        click.echo(json.dumps({**record, "plot": out.plot and str(out.plot)}))
    else:
        decide = stream.to_decide(log.last.estimate) if log.last is not None else ()
        for line in summary_lines(log, stream.sigma_basis, interrupted, decide):
            click.echo(line)
        if out.plot is not None:
            click.echo(f"plot: {out.plot}")
    if interrupted:  # the summary so far is printed; Ctrl-C's exit code, as every verb
        raise SystemExit(INTERRUPTED)


def _monitor_rows(method: RowMethod, src, cal, options, out: _Output) -> None:
    """``monitor --method geometric``: the estimator over all rows so far, frame by frame."""
    from calq_check.rowstream import RowStream
    from calq_check.rowtext import RowLog, decision_line, step_line, summary_lines
    from calq_check.text import header_lines

    with kind_option("--kind"):
        stream = RowStream(method, src, cal, options)

    def header() -> None:
        if not out.as_json:
            calibration, where = stream.calibration, stream.calibration_from
            for line in header_lines(method.description, calibration, where):
                click.echo(line)
        echo_warnings(method.ignored())

    log = RowLog()
    steps, interrupted = _echo_stream(
        stream,
        log,
        header,
        lambda step: "" if out.as_json else step_line(step, method.tolerances),
        lambda d: "" if out.as_json else decision_line(d),
        options.continuous,
        out.plot is not None,
    )
    if out.plot is not None:
        from calq_check.plot import plot_running, row_series

        series = row_series(steps, method.labels, method.tolerances)
        plot_running(out.plot, series, f"calq-check monitor: {method.description}")
    if out.as_json:
        record = _stream_record(log, method.description, interrupted)
        click.echo(json.dumps({**record, "plot": out.plot and str(out.plot)}))
    else:
        for line in summary_lines(log, method.tolerances, interrupted):
            click.echo(line)
        if out.plot is not None:
            click.echo(f"plot: {out.plot}")
    if interrupted:
        raise SystemExit(INTERRUPTED)
