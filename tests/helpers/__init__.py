"""Helpers of the project's own tests (and the loader benchmarks), not part of the installed package:
``tiny`` generates the tiny SynthCity set and the overrides that point a run at it (plus ``free_port`` and
the paper-rehearsal overrides); ``datasets`` writes tiny CMA-Loc / CVOGL / triplet folders for the readers.
Importable as ``helpers`` because pytest puts ``tests/`` on ``sys.path`` (rootdir ``conftest.py``)."""
