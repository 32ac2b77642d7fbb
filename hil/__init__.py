"""hil: orchestration and the ``hil`` CLI (the scenario it runs: the leaf package :mod:`scenario`)."""
