# Optional: `pip install pre-commit && pre-commit install` runs the same checks as `make lint` on commit.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
        args: [--fix]
      - id: ruff-format
  - repo: local
    hooks:
      - id: mypy
        name: mypy (sam6d/)
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
