"""hil: the scenario schema (leaf :mod:`hil.config`), orchestration and the ``hil`` CLI."""
