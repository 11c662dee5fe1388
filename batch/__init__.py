"""Batch generation on Ray (``scripts/batch.py`` is its command): ``items`` (the items and
their settings, read and checked before Ray starts), ``worker`` (one item on a Ray worker:
the same ``core.training.trainer.generate`` call the panel makes, and the test-view report),
``store`` (the output folder: ``results.jsonl`` and each item's files), ``gallery`` (the
``index.html`` of the results), ``cli`` (the command line and the Ray driver).

Ray workers import it from the repository root (``PYTHONPATH`` on this machine, the
uploaded ``working_dir`` on a cluster). It imports ``core`` and ``dev``; ``core`` never
imports it (nor ray).
"""
