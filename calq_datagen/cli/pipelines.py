"""calq-datagen verbs (recipes): ``pipelines``, the pipelines that ship with calq."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import click
import yaml

from calq_datagen.cli.group import cli
from calq_datagen.recipes import pipelines_dir, recipe_file, recipe_names, with_variant
from calq_datagen.run.config import PipelineConfig, from_dict

_UNSET_ROOT = "${DATA_ROOT}"  # shown as it is written: the recipes are listed, not opened


def shipped(name: str) -> PipelineConfig:
    """The shipped recipe ``name`` (an EuRoC name: ``euroc.yaml`` with its sequence), its
    ``${DATA_ROOT}`` left as it is."""
    path = pipelines_dir() / f"{recipe_file(name)}.yaml"
    data = with_variant(name, yaml.safe_load(path.read_text(encoding="utf-8")))
    return from_dict(data, where=str(path), data_root=_UNSET_ROOT)


@dataclass(frozen=True)
class Recipe:
    """One line of ``pipelines``."""

    name: str
    kind: str
    geometry: str
    labels: tuple[str, ...]
    root: str
    sequences: tuple[str, ...]

    @classmethod
    def of(cls, name: str, config: PipelineConfig) -> Recipe:
        source = config.source
        sequences = tuple(source.sequences or ())
        return cls(name, source.kind, config.geometry, config.labels, source.root, sequences)


@cli.command(name="pipelines")
@click.option("--json", "as_json", is_flag=True, help="Print the list as JSON.")
def pipelines_cmd(as_json: bool) -> None:
    """List the pipelines that ship with calq, one line each: name, source kind, geometry,
    labels and where its frames are read (``generate NAME`` uses one; the EuRoC sequences
    share pipelines/euroc.yaml)."""
    recipes = [Recipe.of(name, shipped(name)) for name in recipe_names()]
    if as_json:
        click.echo(json.dumps([dataclasses.asdict(r) for r in recipes], indent=2))
        return
    width = max(len(r.name) for r in recipes)
    for r in recipes:
        sequences = f" {','.join(r.sequences)}" if r.sequences else ""
        click.echo(
            f"{r.name:<{width}}  {r.kind:<14}  {r.geometry:<5}  {','.join(r.labels):<32}  "
            f"{r.root}{sequences}"
        )
    click.echo(f"({len(recipes)} pipelines in {pipelines_dir()})")
