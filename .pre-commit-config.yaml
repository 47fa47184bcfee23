# The checks of `make check` (ruff check over src, tests and research; ruff format and mypy over src), through
# the tools in .venv (make setup installs them: the `dev` extra), so no hook repository is downloaded.
# pre-commit install; pre-commit run --all-files
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
        files: ^(src|tests|research)/
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types: [python]
        files: ^src/
      - id: mypy
        name: mypy src
        entry: .venv/bin/mypy src
        language: system
        types: [python]
        files: ^src/
        pass_filenames: false
