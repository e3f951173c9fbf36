# The checks of `make lint` and `make typecheck`, before each commit: `.venv/bin/pre-commit install`.
# Local hooks on the project's own virtual environment (`make install`), so that they need no
# network and use the same ruff and mypy versions as CI (`make test`).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
        files: ^(calq_common|calq_datagen|calq_train|calq_check|tests|bench|experiments)/
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types: [python]
        files: ^(calq_common|calq_datagen|calq_train|calq_check|tests|bench|experiments)/
      - id: mypy
        name: mypy
        # The whole configured tree ([tool.mypy] in pyproject.toml), not the staged files alone,
        # so that the result is the one CI gets.
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
