# `pre-commit install` once; then every commit runs the checks .ci/run runs (configured in
# pyproject.toml). The versions are the ones pyproject's `lint` extra pins.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
      - id: ruff-format
        args: [--check]
  - repo: local
    hooks:
      # pyright needs the project's dependencies to resolve imports: run it from the project's
      # environment (pip install -e ".[test,lint]"), not from an isolated hook environment
      - id: pyright
        name: pyright
        entry: pyright
        language: system
        types: [python]
        pass_filenames: false
