"""calq's pipeline recipes: where they are, which there are, and the EuRoC sequences that share
one recipe.

The recipes are the YAML files of ``pipelines/`` at the repository's root, which is also the
package ``calq_datagen.pipelines`` (``calq_datagen/pipelines`` links to it; ``pyproject.toml``
ships its ``*.yaml`` as package data), so that an installed wheel finds them by name as a
checkout does: :func:`pipelines_dir`.

The eleven EuRoC MAV sequences differ only in name and sequence: ``pipelines/euroc.yaml`` is
their one recipe (MH_01_easy), and ``euroc_mh01`` .. ``euroc_v203`` (:data:`EUROC_VARIANTS`) are
that recipe with their own name and sequence (:func:`with_variant`), exactly the files they used
to be (the same config, so the same config hash and datasets); ``generate euroc --sequence S``
names the same recipe by its sequence (:func:`sequence_recipe`).
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Any

RECIPES_PACKAGE = "calq_datagen.pipelines"

EUROC_RECIPE = "euroc"
EUROC_SEQUENCES = (
    "MH_01_easy",
    "MH_02_easy",
    "MH_03_medium",
    "MH_04_difficult",
    "MH_05_difficult",
    "V1_01_easy",
    "V1_02_medium",
    "V1_03_difficult",
    "V2_01_easy",
    "V2_02_medium",
    "V2_03_difficult",
)


def euroc_name(sequence: str) -> str:
    """The recipe name of an EuRoC sequence: ``MH_01_easy`` -> ``euroc_mh01``,
    ``V2_03_difficult`` -> ``euroc_v203``."""
    return "euroc_" + "".join(sequence.split("_")[:2]).lower()


EUROC_VARIANTS: dict[str, str] = {euroc_name(s): s for s in EUROC_SEQUENCES}
"""Recipe name -> EuRoC sequence, each ``pipelines/euroc.yaml`` with that sequence."""


def pipelines_dir() -> Path:
    """The folder of the shipped recipes (the package ``calq_datagen.pipelines``)."""
    return Path(str(importlib.resources.files(RECIPES_PACKAGE)))


def recipe_file(name: str) -> str:
    """The file stem that holds recipe ``name`` (``euroc`` for an EuRoC variant)."""
    return EUROC_RECIPE if name in EUROC_VARIANTS else name


def with_variant(name: str, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (the mapping of ``recipe_file(name)``) as recipe ``name``: an EuRoC variant gets
    its name and sequence; any other name is returned unchanged."""
    sequence = EUROC_VARIANTS.get(name)
    if sequence is None or not isinstance(data.get("source"), dict):
        return data
    return {**data, "name": name, "source": {**data["source"], "sequences": [sequence]}}


def sequence_recipe(pipeline: str, sequence: str) -> str:
    """The recipe name of ``pipeline`` with EuRoC ``sequence`` (``generate euroc --sequence
    V1_02_medium`` is ``generate euroc_v102``); ConfigError naming ``--sequence`` for another
    pipeline or an unknown sequence."""
    from calq_common.errors import ConfigError

    if recipe_file(pipeline) != EUROC_RECIPE:
        raise ConfigError(
            f"--sequence: only the EuRoC recipe ({EUROC_RECIPE}) takes a sequence, not {pipeline!r}"
        )
    if sequence not in EUROC_SEQUENCES:
        raise ConfigError(
            f"--sequence: expected one of {', '.join(EUROC_SEQUENCES)}, got {sequence!r}"
        )
    return euroc_name(sequence)


def recipe_names(folder: Path | None = None) -> list[str]:
    """Every generation recipe of ``folder`` (default :func:`pipelines_dir`): the YAML files
    with a ``source:`` (not the training configs), the EuRoC variants in place of their
    recipe, sorted."""
    import yaml

    names = []
    for path in sorted((folder or pipelines_dir()).glob("*.yaml")):
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict) or "source" not in data:
            continue
        names += list(EUROC_VARIANTS) if path.stem == EUROC_RECIPE else [path.stem]
    return sorted(names)
