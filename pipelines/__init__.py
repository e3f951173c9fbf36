"""calq's pipeline recipes as package data: ``pipelines/`` of the repository, installed as
``calq_datagen.pipelines`` (``pyproject.toml``), so that an installed calq finds them by name;
:mod:`calq_datagen.recipes` reads them."""
