# What .ci/run checks before the tests, on every commit: `pip install pre-commit && pre-commit install`.
# The hooks run the project's own tools from the environment (`pip install -e '.[dev,docs]'`).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types_or: [python, pyi, markdown]
        pass_filenames: false
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types_or: [python, pyi, markdown]
        pass_filenames: false
      - id: mypy
        name: mypy (the public API)
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: mkdocs
        name: mkdocs build --strict
        entry: mkdocs build --strict --quiet
        language: system
        files: ^(docs/|mkdocs.yml|cbfrl/)
        pass_filenames: false
