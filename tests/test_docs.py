"""The documents are true to the code.

- The README is at most 250 lines; every command in it (its ``sh`` blocks, and those quoted in
  its prose) parses against the click command trees, and runs in a test or in CI: a README
  command no test passes its verb and options to fails, named. The other user documents'
  commands parse too; the walkthrough's pipeline and calibration.json load.
- The README's verb table lists every verb; it names every extra of pyproject.toml.
- docs/shards.md names exactly the datasets and root attributes of ``shards/schema.py``, with
  their dtypes.
- The experiment pages and BENCHMARKS.md are what their renderers write from the stored
  results; no document links outside the repository or to notes kept elsewhere.
"""

from __future__ import annotations

import ast
import importlib
import re
import shlex
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path

import click
import pytest
from conftest import REPO_ROOT

README = REPO_ROOT / "README.md"
DOCS = REPO_ROOT / "docs"
TESTS = REPO_ROOT / "tests"
CI = REPO_ROOT / ".ci" / "run"
MAX_README_LINES = 250
PROGRAMS = ("calq-datagen", "calq-train", "calq-check")
# A test module runs a program's verbs when it imports its CLI package (in-process) or names
# its console script (a subprocess).
PROGRAM_PACKAGES = {p: p.replace("-", "_") + ".cli" for p in PROGRAMS}
FENCE = re.compile(r"^```(\S*)\s*$")


# -- the README's commands --------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """One command line of the README: the program and its arguments as a shell splits them."""

    line: str
    argv: tuple[str, ...]
    fragment: bool = False
    """Quoted in prose (`calq-train eval --store-sigma`): its verbs and options must exist, but
    it need not be complete."""

    @property
    def program(self) -> str:
        return self.argv[0]

    def options(self) -> set[str]:
        """The long options the line passes (``--out=x`` counts as ``--out``)."""
        return {a.split("=", 1)[0] for a in self.argv[1:] if a.startswith("--")}


def shell_lines(text: str) -> Iterator[str]:
    """The lines of the ``sh`` code blocks of ``text``, continuations joined, comments and
    blank lines dropped."""
    in_sh, pending = False, ""
    for raw in text.splitlines():
        fence = FENCE.match(raw.strip())
        if fence:
            in_sh = not in_sh and fence.group(1) in ("sh", "bash", "shell")
            continue
        if not in_sh:
            continue
        line = pending + raw.strip()
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        code = line.split(" #", 1)[0].strip()
        if code and not code.startswith("#"):
            yield code


INLINE = re.compile(r"`((?:calq-datagen|calq-train|calq-check|make) [^`]+)`")


def inline_commands(text: str) -> list[str]:
    """The commands quoted in the prose (outside code blocks, a quote may wrap a line):
    `calq-check eval --shards ...`."""
    prose, in_block = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            in_block = not in_block
        elif not in_block:
            prose.append(line)
    return [" ".join(q.split()) for q in INLINE.findall("\n".join(prose))]


def commands_of(doc: Path) -> list[Command]:
    """The commands of ``doc``: its ``sh`` blocks' lines and those quoted in its prose."""
    text = doc.read_text()
    shell = dict.fromkeys(shell_lines(text))
    quoted = dict.fromkeys(q for q in inline_commands(text) if q not in shell)
    return [
        *(Command(line, tuple(shlex.split(line))) for line in shell),
        *(Command(line, tuple(shlex.split(line)), fragment=True) for line in quoted),
    ]


def readme_commands() -> list[Command]:
    return commands_of(README)


def test_readme_is_short_and_its_shell_blocks_hold_only_commands():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines"
    strays = [c.line for c in readme_commands() if c.program not in (*PROGRAMS, "make")]
    assert not strays, (
        f"sh blocks hold only calq-* and make commands (so each is checked): {strays}"
    )
    assert len(readme_commands()) >= 5


@cache
def group_of(program: str) -> click.Group:
    """The click group behind ``program``'s console script."""
    (script,) = [e for e in entry_points(group="console_scripts") if e.name == program]
    module = importlib.import_module(script.module)
    register = getattr(module, "register", None)  # calq-check adds its verbs when it starts
    if callable(register):
        register()
    groups = [v for v in vars(module).values() if isinstance(v, click.Group)]
    return next(g for g in groups if g.name == program)


def resolve(program: str, args: list[str], fragment: bool = False) -> list[str]:
    """Parse ``args`` as ``program``'s command tree does, without running anything: the verbs
    must exist and every option must parse (names, values, choices, required ones); of a
    ``fragment`` only the verbs and the option names are checked. Raises
    :class:`click.UsageError` (or another click error) when they do not; returns the verbs."""
    command: click.Command = group_of(program)
    ctx = click.Context(command, info_name=program)
    verbs: list[str] = []
    while isinstance(command, click.Group):
        if not args:
            raise click.UsageError(f"{program} {' '.join(verbs)}: no verb", ctx)
        name, sub, args = command.resolve_command(ctx, args)
        assert sub is not None and name is not None
        verbs.append(name)
        command = sub
        ctx = click.Context(command, info_name=name, parent=ctx)
    if fragment:
        known = {o for p in command.params for o in (*p.opts, *p.secondary_opts)}
        unknown = sorted({a for a in args if a.startswith("--")} - known)
        if unknown:
            raise click.NoSuchOption(unknown[0], ctx=ctx)
        return verbs
    with command.make_context(verbs[-1], list(args), parent=ctx.parent, resilient_parsing=False):
        pass
    return verbs


@pytest.fixture
def paths_need_not_exist(monkeypatch):
    """The README's file arguments (``good/``, ``ref.json``) are examples: parse them without
    checking that they exist."""
    convert = click.Path.convert

    def lenient(self, value, param, ctx):
        exists, self.exists = self.exists, False
        try:
            return convert(self, value, param, ctx)
        finally:
            self.exists = exists

    monkeypatch.setattr(click.Path, "convert", lenient)


# The README's commands, and those of the other user documents (parsed too, so that they cannot
# go stale; not docs/cli.md, generated from the commands, nor the experiments' run logs).
USER_DOCS = [README, *(p for p in sorted(DOCS.glob("*.md")) if p.name != "cli.md")]
CALQ_COMMANDS = [c for d in USER_DOCS for c in commands_of(d) if c.program in PROGRAMS]


@pytest.mark.parametrize("command", CALQ_COMMANDS, ids=[c.line for c in CALQ_COMMANDS])
def test_readme_command_parses(command, paths_need_not_exist):
    try:
        resolve(command.program, list(command.argv[1:]), command.fragment)
    except click.ClickException as exc:
        pytest.fail(f"README: {command.line}\n  {exc.format_message()}")


@pytest.mark.parametrize("command", CALQ_COMMANDS, ids=[c.line for c in CALQ_COMMANDS])
def test_readme_command_names_files_that_ship(command):
    """A file of the repository a command names (a recipe, a training config) exists."""
    shipped = [a for a in command.argv if a.startswith(("pipelines/", "docs/", "tests/"))]
    missing = [a for a in shipped if not (REPO_ROOT / a).exists()]
    assert not missing, f"{command.line}: {missing} do not exist"


def test_the_walkthrough_pipeline_loads(tmp_path):
    """docs/own-rig.md's example pipeline is one calq reads (every key known, every value
    valid)."""
    from calq_datagen.run.config import load_config

    blocks = re.findall(r"```yaml\n(.*?)```", (DOCS / "own-rig.md").read_text(), re.S)
    assert blocks, "docs/own-rig.md shows an example pipeline"
    for k, block in enumerate(blocks):
        (tmp_path / f"p{k}.yaml").write_text(block)
        config = load_config(tmp_path / f"p{k}.yaml")
        assert config.source.kind == "folder"


def test_the_walkthrough_calibration_json_loads():
    from calq_datagen.geometry.calibration import StereoCalibration

    (block,) = re.findall(r"```json\n(.*?)```", (DOCS / "own-rig.md").read_text(), re.S)
    calib = StereoCalibration.from_json(block, source="docs/own-rig.md")
    assert calib.image_size == (1280, 720) and calib.T_right_left[0] == pytest.approx(-0.12)


# -- ... and each runs in a test or in CI ------------------------------------------------------


def _words(value: str) -> set[str]:
    return {value.strip(), *value.split()}


def _arguments(node: ast.AST) -> set[str]:
    """The strings under ``node`` that can be a command's arguments, with their words: the
    constants passed to a call or listed in a list or tuple. Not what only describes the CLI:
    dict keys and values, sets, comparisons and asserts (``{"calq-train fit"} <= verbs``)."""
    out: set[str] = set()

    def take(arg: ast.AST) -> None:
        arg = arg.value if isinstance(arg, ast.Starred) else arg
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            out.update(_words(arg.value))
        elif isinstance(arg, ast.JoinedStr):
            for part in arg.values:
                if isinstance(part, ast.Constant) and isinstance(part.value, str):
                    out.update(_words(part.value))

    def visit(n: ast.AST) -> None:
        if isinstance(n, ast.Assert | ast.Dict | ast.Set | ast.Compare):
            return
        if isinstance(n, ast.Call):
            for arg in (*n.args, *(k.value for k in n.keywords)):
                take(arg)
        elif isinstance(n, ast.List | ast.Tuple):
            for element in n.elts:
                take(element)
        for child in ast.iter_child_nodes(n):
            visit(child)

    visit(node)
    return out


def _imported(tree: ast.Module) -> list[str]:
    """The modules ``tree`` imports, anywhere in it (a test may import its CLI inside)."""
    names = []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom) and n.module:
            names.append(n.module)
        elif isinstance(n, ast.Import):
            names += [a.name for a in n.names]
    return names


def _programs(tree: ast.Module) -> set[str]:
    """The programs a test module runs itself: those whose CLI package it imports, or whose
    console script it names (a subprocess)."""
    found = {
        program
        for program, package in PROGRAM_PACKAGES.items()
        for m in _imported(tree)
        if m == package or m.startswith(package + ".")
    }
    for n in ast.walk(tree):
        if isinstance(n, ast.Constant) and isinstance(n.value, str):
            found.update(p for p in PROGRAMS if n.value == p or n.value.endswith("/" + p))
    return found


def _reached(test: ast.FunctionDef, helpers: dict[str, ast.FunctionDef]) -> set[str]:
    """The arguments of ``test`` and of the module's helpers and fixtures it reaches: those it
    calls by name or takes as a parameter, and theirs in turn."""
    seen: set[str] = set()
    todo: list[ast.AST] = [test]
    out: set[str] = set()
    while todo:
        node = todo.pop()
        out |= _arguments(node)
        names = {a.arg for a in node.args.args} if isinstance(node, ast.FunctionDef) else set()
        names |= {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
        for name in names & set(helpers) - seen:
            seen.add(name)
            todo.append(helpers[name])
    return out


@cache
def _test_functions() -> list[tuple[frozenset[str], frozenset[str]]]:
    """Per test function: the programs its module runs (itself or through a test module it
    imports a helper from) and the strings it can pass to one (its own, those of the helpers
    and fixtures it reaches, and the module's top-level lists of arguments)."""
    trees = {p: ast.parse(p.read_text()) for p in sorted(TESTS.rglob("*.py"))}
    del trees[Path(__file__)]
    own: dict[str, set[str]] = {}  # by module name, as tests import each other
    for path, tree in trees.items():
        own.setdefault(path.stem, set()).update(_programs(tree))
    found = []
    for path, tree in trees.items():
        programs = frozenset(own[path.stem].union(*(own[m] for m in _imported(tree) if m in own)))
        functions = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
        shared = set().union(*(_arguments(n) for n in tree.body if not isinstance(n, functions)))
        helpers = {
            n.name: n
            for n in tree.body
            if isinstance(n, ast.FunctionDef) and not n.name.startswith("test")
        }
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test"):
                found.append((programs, frozenset(_reached(node, helpers) | shared)))
    return found


def covered(command: Command, verbs: list[str]) -> bool:
    """Some test function of a module that runs ``command``'s program passes its verbs and all
    of its options."""
    need = {*verbs, *command.options()}
    return any(
        command.program in programs and need <= strings for programs, strings in _test_functions()
    )


def make_covered(command: Command) -> bool:
    """CI runs it, or a test runs ``make`` with its targets and variables."""
    if command.line in CI.read_text():
        return True
    words = list(command.argv[1:])
    need = {"make", *(w.split("=", 1)[0] + "=" if "=" in w else w for w in words)}
    return any(
        need <= {s if "=" not in s else s.split("=", 1)[0] + "=" for s in strings}
        for _, strings in _test_functions()
    )


@pytest.mark.parametrize("command", readme_commands(), ids=[c.line for c in readme_commands()])
def test_readme_command_runs_in_a_test_or_ci(command, paths_need_not_exist):
    if command.program == "make":
        assert make_covered(command), f"README: `{command.line}` runs in no test and not in CI"
        return
    verbs = resolve(command.program, list(command.argv[1:]), command.fragment)
    assert covered(command, verbs), (
        f"README: `{command.line}`: no test runs {command.program} {' '.join(verbs)} with "
        + ", ".join(sorted(command.options()))
    )


def test_the_coverage_check_can_fail(paths_need_not_exist):
    line = "calq-check check --pairs live/ --an-option-no-test-passes 3"
    assert not covered(Command(line, tuple(shlex.split(line))), ["check"])
    assert not make_covered(Command("make no-such-target", ("make", "no-such-target")))
    with pytest.raises(click.UsageError):
        resolve("calq-check", ["no-such-verb"])
    with pytest.raises(click.UsageError):
        resolve("calq-check", ["check", "--an-option-no-test-passes", "3"])


def verbs_of(program: str) -> list[str]:
    """Every visible command line of ``program``: ``calq-datagen generate``, ``calq-datagen
    calib show`` ..."""

    def walk(prefix: str, group: click.Group) -> Iterator[str]:
        for name, command in sorted(group.commands.items()):
            if command.hidden:
                continue
            if isinstance(command, click.Group):
                yield from walk(f"{prefix} {name}", command)
            else:
                yield f"{prefix} {name}"

    return list(walk(program, group_of(program)))


def test_readme_lists_every_verb_once():
    rows = [r for r in README.read_text().splitlines() if r.startswith("| `calq-")]
    listed = [re.match(r"\| `([^`]+)`", r).group(1) for r in rows]
    verbs = [v for p in PROGRAMS for v in verbs_of(p)]
    assert sorted(listed) == sorted(verbs), (
        f"README's verb table: missing {sorted(set(verbs) - set(listed))}, "
        f"unknown {sorted(set(listed) - set(verbs))}"
    )


def test_readme_names_every_extra():
    import tomllib

    extras = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    text = README.read_text()
    missing = [e for e in extras if f"`{e}`" not in text]
    assert not missing, f"README does not name the extras {missing}"


# -- the shard format page against the schema -------------------------------------------------


def _table_names(text: str, heading: str) -> set[str]:
    """The backticked names in the first column of the table under ``## heading``."""
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in section.splitlines() if r.startswith("| `")]
    return {name for r in rows for name in re.findall(r"`([^`]+)`", r.split("|")[1])}


def schema_datasets() -> set[str]:
    from calq_datagen.shards import schema

    return {
        *schema.IMAGE_DATASETS,
        *schema.LABEL_DTYPES,
        *schema.EXTRA_LABEL_DTYPES,
        *schema.RECTIFICATION_SHAPES,
        *schema.SEQUENCE_DATASETS,
        "frame",  # the reader requires it beside LABEL_DTYPES (shards/reader.py)
    }


def schema_attributes() -> set[str]:
    """Every root attribute a shard may carry: the schema's required and JSON ones, what
    :meth:`DatasetInfo.to_attrs` writes for a drift, balanced dataset, and the writer's own."""
    from calq_datagen.geometry.rectify import RectificationSpec
    from calq_datagen.shards import schema
    from calq_datagen.shards.info import DatasetInfo
    from calq_datagen.synthetic import default_calibration

    info = DatasetInfo(
        calibration_json=default_calibration().to_json(),
        d_thr=(0.05,) * 6,
        delta_thr=1.0,
        range_factor=1.5,
        seed=0,
        rectification=RectificationSpec((64, 32)),
        pipeline="{}",
        image_shape=(32, 64, 3),
        geometry="drift",
        crop=(0, 0, 10, 10),
        sampling="balanced",
        label_high=2.0,
    )
    written_by_the_writer = {"split", "schema_version", "calq_version"}
    return {*schema.REQUIRED_ATTRS, *schema.JSON_ATTRS, *info.to_attrs(), *written_by_the_writer}


@pytest.mark.parametrize(
    ("heading", "expected"),
    [("Datasets", schema_datasets), ("Root attributes", schema_attributes)],
)
def test_shards_page_names_exactly_the_schema(heading, expected):
    documented = _table_names((DOCS / "shards.md").read_text(), heading)
    want = expected()
    assert not want - documented, f"docs/shards.md lacks {sorted(want - documented)}"
    assert not documented - want, f"docs/shards.md names {sorted(documented - want)}, unknown"


def test_shards_page_gives_the_schema_dtypes():
    import numpy as np

    from calq_datagen.shards import schema

    dtypes = {
        **dict.fromkeys(schema.IMAGE_DATASETS, np.dtype(np.uint8)),
        **schema.LABEL_DTYPES,
        **schema.EXTRA_LABEL_DTYPES,
        **dict.fromkeys(schema.RECTIFICATION_SHAPES, np.dtype(np.float64)),
        **schema.SEQUENCE_DATASETS,
    }
    section = (DOCS / "shards.md").read_text().split("## Datasets\n", 1)[1].split("\n## ", 1)[0]
    wrong = []
    for row in (r for r in section.splitlines() if r.startswith("| `")):
        cells = [c.strip() for c in row.strip("|").split("|")]
        for name in re.findall(r"`([^`]+)`", cells[0]):
            if name in dtypes and cells[1] != dtypes[name].name:
                wrong.append(f"{name}: {cells[1]}, schema {dtypes[name].name}")
    assert not wrong, f"docs/shards.md dtypes: {wrong}"


# -- rendered pages ---------------------------------------------------------------------------


def test_experiment_pages_hold_the_stored_results():
    from experiments.pages import DOCS as PAGES_DIR
    from experiments.pages import ESTIMATOR_PAGE, PAGES, rendered

    stale = [
        p
        for p in (*PAGES, ESTIMATOR_PAGE)
        if rendered(PAGES_DIR / p) != (PAGES_DIR / p).read_text()
    ]
    assert not stale, f"run python -m experiments.pages: {stale} differ from the stored results"


def test_benchmarks_is_what_the_renderer_writes():
    import json

    from bench.common import LAST_RESULTS
    from bench.generator_speed import with_section
    from bench.report import render

    stored = json.loads(LAST_RESULTS.read_text())
    text = with_section(
        render(stored, stored.get("command", "make bench")), stored.get("generator")
    )
    assert text == (REPO_ROOT / "BENCHMARKS.md").read_text(), (
        "BENCHMARKS.md differs from what its renderer writes (a new docs/experiments page, or "
        "changed results): rewrite it with python -m bench.run --render"
    )


# -- links ------------------------------------------------------------------------------------

DOCUMENTS = [README, REPO_ROOT / "BENCHMARKS.md", *sorted(DOCS.rglob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: str(p.relative_to(REPO_ROOT)))
def test_documents_point_inside_the_repository(doc):
    text = doc.read_text()
    assert "shared/docs" not in text and "method notes" not in text, (
        f"{doc.name}: points to notes outside the repository (docs/method.md holds them)"
    )
    for target in LINK.findall(text):
        if target.startswith(("http://", "https://", "#")):
            continue
        path = (doc.parent / target.split("#", 1)[0]).resolve()
        assert path.exists(), f"{doc.name}: link {target} does not exist"
        assert REPO_ROOT in path.parents or path == REPO_ROOT, f"{doc.name}: {target} leaves"


def test_stored_commands_print_relative_to_any_checkout():
    """The experiments' stored commands name the checkout they ran in; the pages print them
    the same from any clone (CI's is elsewhere)."""
    from experiments.long import REPO, shown_command

    ran = "/somewhere/else/.venv/bin/calq-train fit --config /somewhere/else/runs/x.yaml"
    assert shown_command(ran) == ".venv/bin/calq-train fit --config /somewhere/else/runs/x.yaml"
    assert shown_command(f"{REPO}/.venv/bin/calq-check eval --out {REPO}/runs/e") == (
        ".venv/bin/calq-check eval --out runs/e"
    )
