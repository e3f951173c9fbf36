"""``docs/cli.md``: the reference of every verb of the three calq CLIs, rendered from their click
commands, so that it cannot drift from them (``tests/test_cli_rules.py`` fails when the file is
not what :func:`render` gives).

Regenerate it with ``.venv/bin/python -m calq_common.cli_reference > docs/cli.md``.

:func:`render` is pure (it takes the groups); :func:`calq_groups` is the one place that imports
all three CLIs, inside the function, so that nothing of calq_common depends on them at import.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import click

REGENERATE = ".venv/bin/python -m calq_common.cli_reference > docs/cli.md"

GRAMMAR = """\
One grammar holds across `calq-datagen`, `calq-train` and `calq-check` (checked by
`tests/test_cli_rules.py`, which walks the click commands):

- **A dataset** (a folder with `manifest.json`, or one shard file) is always `--shards PATH`.
- **Positional arguments** are the one input a verb is about when it is not a dataset:
  `generate PIPELINE`, `odometry PIPELINE`, `frames ROOT`, `monitor SOURCE`, `correlate CSV`,
  and `calib show PATH [PATH2]` (the calibration it shows).
- **Raw pairs**: `--left L --right R` (one pair, or repeated), `--pairs DIR` (a folder with
  `left/` and `right/`, or a source root); the **source kind** of a root is `--kind` everywhere.
- **A calibration** is read with `--calib` (`calib show`: its argument) and always the same
  companions: `--format`
  (calibration format, `auto` by default), `--cameras`, `--rectified-calib` (KITTI: the
  calibration of the rectified images), `--image-size` (for files without it), `--units`.
  `--rectified` alone means *the images* are already rectified (the estimator's).
- **Stream length**: `--frames N` is how many frames to render (`synth`); `--max-frames N`
  uses the first N frames of a source or stream; `--max-samples N` the first N samples of a
  dataset split; `--window K` the median over K frames of one drift (`calq-train eval`).
- **Output**: `--out` is where a verb writes; `--overwrite` replaces what is there;
  `--resume` continues it. `--json` prints the verb's result as JSON (every verb that reports
  one), `--no-progress` hides the progress bar (every verb that draws one), `--plot` writes a
  PNG.
- **Formats**: `--format` is only ever a calibration format; `calq-train export` names its
  export format `--to`.
- **Splits**: a source's frames go to `train` or `test` by a draw of (split seed, frame id);
  the frame id is `<sequence>/<frame name>` and a folder source's sequence is its folder name
  (or the pipeline's `name:`), so the same images under another folder name split
  differently: keep the folder name (or set `name:`) to keep a split.
- **Errors** a user can cause are one line on stderr naming the thing and what was expected,
  exit code 2; Ctrl-C is one line and exit code 130.
"""


def _commands(group: click.Group, path: str) -> Iterator[tuple[str, click.Command]]:
    """``(command path, command)`` of every verb under ``group``, sub-groups walked, by name."""
    for name in sorted(group.commands):
        cmd = group.commands[name]
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{path} {name}")
        else:
            yield f"{path} {name}", cmd


def verbs(groups: Sequence[click.Group]) -> list[tuple[str, click.Command]]:
    """Every verb of ``groups`` as ``(command path, command)``, e.g. ``calq-datagen calib show``."""
    return [v for g in groups for v in _commands(g, g.name or "calq")]


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _section(path: str, cmd: click.Command) -> list[str]:
    ctx = click.Context(cmd, info_name=path)
    usage = " ".join([path, *cmd.collect_usage_pieces(ctx)])
    lines = [f"## {path}", "", "```", usage, "```", ""]
    for paragraph in (cmd.help or "").split("\n\n"):
        lines += [" ".join(paragraph.split()), ""]
    rows = [
        record
        for p in cmd.get_params(ctx)
        if isinstance(p, click.Option)
        and "--help" not in p.opts
        and (record := p.get_help_record(ctx)) is not None
    ]
    args = [p for p in cmd.params if isinstance(p, click.Argument)]
    if args:
        lines.append("Arguments: " + ", ".join(f"`{a.make_metavar(ctx)}`" for a in args) + ".")
        lines.append("")
    if rows:
        lines += ["| option | meaning |", "| --- | --- |"]
        lines += [f"| `{_cell(opts)}` | {_cell(text)} |" for opts, text in rows]
        lines.append("")
    return lines


def render(groups: Sequence[click.Group]) -> str:
    """The whole of ``docs/cli.md`` for ``groups``: the grammar, then one section per verb."""
    found = verbs(groups)
    lines = [
        "# Command-line reference",
        "",
        f"<!-- Generated from the click commands: {REGENERATE}",
        "     (tests/test_cli_rules.py fails when this file is out of date). -->",
        "",
        GRAMMAR,
        "Verbs: " + ", ".join(f"`{path}`" for path, _ in found) + ".",
        "",
    ]
    for path, cmd in found:
        lines += _section(path, cmd)
    return "\n".join(lines).rstrip() + "\n"


def calq_groups() -> list[click.Group]:
    """The groups of ``calq-datagen``, ``calq-train`` and ``calq-check``, every verb registered."""
    from calq_check.cli import cli as check_cli
    from calq_check.cli import register
    from calq_datagen.cli import cli as datagen_cli
    from calq_train.cli import cli as train_cli

    register()
    return [datagen_cli, train_cli, check_cli]


if __name__ == "__main__":
    print(render(calq_groups()), end="")
