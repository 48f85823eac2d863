# Optional (pip install pre-commit && pre-commit install): the `make lint` check on the staged files before each
# commit. The rules are in pyproject.toml; keep rev equal to the ruff pin in requirements.txt.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        files: ^(niva|tests|bench)/
        args: [--force-exclude]  # honour pyproject's extend-exclude for the files pre-commit passes
