"""One CLI grammar across calq-datagen, calq-train and calq-check, checked on the click commands.

The rules (docs/cli.md states them for users):

- every option of every verb is in :data:`MEANINGS`, which gives each name one meaning and the
  one type family it takes (a name with two meanings cannot be written down in it);
- every verb reports a result, so every verb has ``--json``;
- every verb whose code opens a progress bar has ``--no-progress``;
- every verb that reads a calibration has ``--calib`` and all of :data:`CALIBRATION_OPTIONS`;
- docs/cli.md is what :func:`calq_common.cli_reference.render` gives for the three CLIs.

Each rule is a function returning its violations, so that the self-tests below can show that it
finds them on a small bad click group.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Iterable

import click
import pytest
from conftest import REPO_ROOT

from calq_common.cli_reference import REGENERATE, calq_groups, render, verbs

# option -> (meaning, type family). Families: click's type names with the ranges folded in
# ("integer range" is "integer"), "path" for files and folders, "flag", and calq's own types by
# their names.
MEANINGS: dict[str, tuple[str, str]] = {
    "--all": ("judge every pair, not only up to a decision", "flag"),
    "--allow-upscale": ("accept an output size above the input's", "flag"),
    "--alpha": ("rectification free scaling", "float"),
    "--arch": ("the network architecture", "text"),
    "--ate-limit": ("ATE RMSE under which odometry works", "float"),
    "--backend": ("the parallel backend", "choice"),
    "--band-px": ("the rows prior of the matcher", "float"),
    "--batch-size": ("samples per step", "integer"),
    "--calib": ("the calibration file or folder to read", "path"),
    "--cameras": ("the camera pair", "A,B"),
    "--checkpoint": ("a CalQNet checkpoint of calq-train fit", "path"),
    "--config": ("a training config YAML", "path"),
    "--continuous": ("go on after a decision", "flag"),
    "--d-thr": ("the disturbance threshold d_thr (one or six numbers)", "D_THR"),
    "--data-root": ("substituted for ${DATA_ROOT} in a pipeline", "path"),
    "--device": ("the torch device", "choice"),
    "--disparities": ("the harm labels' scene disparities", "PX,PX,..."),
    "--disturbance": ("a 6-DoF disturbance", "x,y,z,a,b,g"),
    "--drive": ("a KITTI drive", "text"),
    "--e-epi-frames": ("frames whose median gives e_epi", "integer"),
    "--epochs": ("epochs to train", "integer"),
    "--every": ("every N-th pair of a bag", "integer"),
    "--format": ("the calibration format", "choice"),
    "--frames": ("how many frames to render", "integer"),
    "--full": ("every table, not the summary", "flag"),
    "--geometry": ("the harm labels' geometry: paper or drift", "choice"),
    "--image-size": ("the image size of a calibration file without one", "WxH"),
    "--index": ("a sample number", "integer"),
    "--input-size": ("the network's input size", "WxH"),
    "--json": ("print the verb's result as JSON", "flag"),
    "--kind": ("the source kind (layout) of a root", "choice"),
    "--left": ("a raw left image", "path"),
    "--left-topic": ("a bag's left image topic", "text"),
    "--lr": ("the learning rate", "float"),
    "--matcher": ("the row matcher of the estimator", "choice"),
    "--max-depth-error": ("the tolerated depth error, a fraction", "float"),
    "--max-frames": ("use the first N frames of a source or stream", "integer"),
    "--max-misalignment-px": ("the tolerated vertical misalignment, px", "float"),
    "--max-samples": ("use the first N samples of a dataset split", "integer"),
    "--max-wode": ("the tolerated WODE", "float"),
    "--method": ("who judges: network or geometric", "choice"),
    "--no-progress": ("draw no progress bar", "flag"),
    "--no-verify": ("skip the shard checksum check", "flag"),
    "--out": ("where the verb writes", "path"),
    "--out-calib": ("where the corrected calibration goes", "path"),
    "--output-size": ("the output image size", "WxH"),
    "--overwrite": ("replace what is in the output", "flag"),
    "--pairs": ("a folder of raw pairs or a source root", "path"),
    "--plot": ("write a PNG figure", "path"),
    "--prefer": ("KITTI extract or sync images", "choice"),
    "--range": ("disturbances over [-range d_thr, range d_thr]", "float"),
    "--ratio": ("the share of frames in the train split", "float"),
    "--rectified": ("the images are already rectified", "flag"),
    "--rectified-calib": ("KITTI: the calibration of the rectified images", "flag"),
    "--reference": ("a reference of calq-check reference", "path"),
    "--remap": ("the remap path of rectification", "choice"),
    "--render-size": ("the size to render at", "WxH"),
    "--resume": ("continue the run in the output", "flag"),
    "--right": ("a raw right image", "path"),
    "--right-topic": ("a bag's right image topic", "text"),
    "--rule": ("the decision rule", "choice"),
    "--samples-per-frame": ("samples per frame", "integer"),
    "--samples-per-shard": ("shard capacity", "integer"),
    "--scheduler": ("a dask scheduler address", "text"),
    "--seed": ("the seed of the verb's random draws", "integer"),
    "--sequence": ("a recorded sequence of a source", "text"),
    "--shards": ("a dataset (folder with manifest.json, or a shard)", "path"),
    "--sigma": ("the sigma of the 2 sigma rule", "float"),
    "--skip-bad": ("skip frames with unreadable images", "flag"),
    "--split": ("a split of a dataset", "choice"),
    "--steps": ("grid points per DoF", "integer"),
    "--store-sigma": ("store the measured sigma in the checkpoint", "flag"),
    "--to": ("the export format", "choice"),
    "--tolerance-ns": ("the stereo pairing tolerance", "integer"),
    "--trials": ("random disturbances to evaluate", "integer"),
    "--units": ("the length unit of a calibration file", "choice"),
    "--vocabulary": ("a DBoW2 vocabulary", "path"),
    "--window": ("the median over K frames of one drift", "integer"),
    "--workers": ("worker processes", "integer"),
    "--works-below": ("ground truth 'still works' below this WODE", "float"),
    "--x": ("a CSV column", "text"),
    "--y": ("a CSV column", "text"),
}
# Types that take the same values as a family: fit's --shards PATH[:WEIGHT] is a dataset folder
# with an optional sampling weight.
FAMILY_OF = {
    "integer range": "integer",
    "float range": "float",
    "directory": "path",
    "file": "path",
    "PATH[:WEIGHT]": "path",
}
CALIBRATION_OPTIONS = ("--calib", "--format", "--cameras", "--rectified-calib", "--image-size")
CALIBRATION_OPTIONS += ("--units",)
# The verb whose subject is the calibration itself takes it as its argument (PATH [PATH2]).
CALIBRATION_ARGUMENT = {"calq-datagen calib show"}
# What opens a progress bar in a verb's code (the library never draws one:
# calq_common.progress), and what reads a calibration.
BAR_CALLS = re.compile(r"\b(progress_bar|_batch_bar|_BarOnFirstCall|rendering_progress)\(")
CALIB_CALLS = re.compile(r"\b(open_calibration|load_calibration|read_calib|calib_of|_stored)\(")


def family(param: click.Parameter) -> str:
    if isinstance(param, click.Option) and param.is_flag:
        return "flag"
    name = param.type.name
    return FAMILY_OF.get(name, name)


def _options(cmd: click.Command) -> list[click.Option]:
    return [p for p in cmd.params if isinstance(p, click.Option)]


def _names(cmd: click.Command) -> set[str]:
    return {o for p in _options(cmd) for o in p.opts}


def _source(cmd: click.Command) -> str:
    """The verb's callback and the module-level helpers it calls by name (one level)."""
    callback = inspect.unwrap(cmd.callback)  # type: ignore[arg-type]
    text = inspect.getsource(callback)
    module = inspect.getmodule(callback)
    for name in re.findall(r"\b(_\w+)\(", text):
        helper = getattr(module, name, None)
        if inspect.isfunction(helper):
            text += inspect.getsource(helper)
    return text


def meaning_violations(found: Iterable[tuple[str, click.Command]]) -> list[str]:
    """Options missing from :data:`MEANINGS`, of another type family than theirs, or with a
    second name (every option has one name, ``--x``)."""
    bad = []
    for path, cmd in found:
        for p in _options(cmd):
            if len(p.opts) != 1 or p.secondary_opts:
                bad.append(f"{path} {'/'.join(p.opts)}: one name per option")
            name = p.opts[0]
            if name not in MEANINGS:
                bad.append(f"{path} {name}: not in MEANINGS (give it a meaning, or reuse a name)")
            elif family(p) != MEANINGS[name][1]:
                bad.append(
                    f"{path} {name}: type {family(p)}, but {name} is {MEANINGS[name][1]} "
                    f"({MEANINGS[name][0]})"
                )
    return bad


def json_violations(found: Iterable[tuple[str, click.Command]]) -> list[str]:
    return [f"{path}: no --json" for path, cmd in found if "--json" not in _names(cmd)]


def progress_violations(found: Iterable[tuple[str, click.Command]]) -> list[str]:
    return [
        f"{path}: draws a progress bar without --no-progress"
        for path, cmd in found
        if BAR_CALLS.search(_source(cmd)) and "--no-progress" not in _names(cmd)
    ]


def calibration_violations(found: Iterable[tuple[str, click.Command]]) -> list[str]:
    bad = []
    for path, cmd in found:
        names = _names(cmd)
        if "--calib" in names or CALIB_CALLS.search(_source(cmd)):
            given = names | ({"--calib"} if path in CALIBRATION_ARGUMENT else set())
            missing = [o for o in CALIBRATION_OPTIONS if o not in given]
            if missing:
                bad.append(f"{path}: reads a calibration without {', '.join(missing)}")
    return bad


@pytest.fixture(scope="module")
def calq_verbs() -> list[tuple[str, click.Command]]:
    return verbs(calq_groups())


def test_the_three_clis_have_their_verbs(calq_verbs):
    paths = {path for path, _ in calq_verbs}
    assert {"calq-datagen generate", "calq-train fit", "calq-check monitor"} <= paths
    assert {"calq-datagen pipelines", "calq-datagen calib show"} <= paths
    assert not {"calq-train check", "calq-train monitor"} & paths  # calq-check's alone


def test_every_option_has_one_meaning_and_type(calq_verbs):
    assert meaning_violations(calq_verbs) == []


def test_no_unused_meanings(calq_verbs):
    used = {n for _, cmd in calq_verbs for n in _names(cmd)}
    assert set(MEANINGS) - used == set()


def test_every_verb_has_json(calq_verbs):
    assert json_violations(calq_verbs) == []


def test_every_verb_with_a_bar_has_no_progress(calq_verbs):
    assert progress_violations(calq_verbs) == []
    drawing = {p for p, cmd in calq_verbs if BAR_CALLS.search(_source(cmd))}
    assert {"calq-datagen generate", "calq-datagen synth", "calq-train fit"} <= drawing


def test_every_verb_that_reads_a_calibration_has_its_options(calq_verbs):
    assert calibration_violations(calq_verbs) == []
    reading = {p for p, cmd in calq_verbs if "--calib" in _names(cmd)}
    assert {"calq-check check", "calq-check monitor", "calq-check estimate"} <= reading
    assert {"calq-check reference", "calq-datagen synth", "calq-datagen frames"} <= reading


def test_docs_cli_md_is_up_to_date():
    text = (REPO_ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert text == render(calq_groups()), f"docs/cli.md is out of date: run {REGENERATE}"


# -- the rules can fail ------------------------------------------------------------------------


def _bad_group() -> click.Group:
    """A small group breaking every rule once."""

    @click.group(name="bad")
    def bad() -> None:
        pass

    @bad.command(name="count")
    @click.option("--frames", type=click.Path(), help="A window: another meaning, another type.")
    @click.option("--force", is_flag=True, help="A second name for overwrite.")
    @click.option("--out", "-o", type=click.Path(), help="Two names.")
    def count(frames, force, out) -> None:
        from calq_common.progress import progress_bar

        with progress_bar(total=1, desc="count", unit="frame") as advance:
            advance(1)

    @bad.command(name="show")
    @click.option("--calib", type=click.Path(), help="A calibration without its options.")
    @click.option("--json", "as_json", is_flag=True)
    def show(calib, as_json) -> None:
        pass

    @bad.command(name="read")
    @click.option("--json", "as_json", is_flag=True)
    def read(as_json) -> None:
        from calq_datagen.formats import load_calibration

        load_calibration("calib.json")

    return bad


def test_the_rules_find_a_bad_group():
    found = verbs([_bad_group()])
    assert meaning_violations(found) == [
        "bad count --frames: type path, but --frames is integer (how many frames to render)",
        "bad count --force: not in MEANINGS (give it a meaning, or reuse a name)",
        "bad count --out/-o: one name per option",
    ]
    assert json_violations(found) == ["bad count: no --json"]
    assert progress_violations(found) == ["bad count: draws a progress bar without --no-progress"]
    assert calibration_violations(found) == [
        "bad read: reads a calibration without --calib, --format, --cameras, "
        "--rectified-calib, --image-size, --units",
        "bad show: reads a calibration without --format, --cameras, --rectified-calib, "
        "--image-size, --units",
    ]


def test_the_docs_check_sees_a_change():
    group = _bad_group()
    before = render([group])
    group.commands["show"].params[0].help = "Another help text."
    assert render([group]) != before and "Another help text." in render([group])
