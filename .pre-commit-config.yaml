# pre-commit (https://pre-commit.com): the checks of `make lint`. `pip install pre-commit && pre-commit install`.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8  # the ruff of the dev environment (`ruff --version`)
    hooks:
      - id: ruff
      - id: ruff-format
  - repo: local
    hooks:
      # as `make lint`: the whole configured tree ([tool.mypy] in pyproject.toml), with the project's environment
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
