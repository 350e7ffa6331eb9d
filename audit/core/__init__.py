"""The ground every other package stands on: errors, atomic files and owned output
folders, provenance, progress, signing, the mergeable accumulators, the corruptions, the
metric catalogue, results.json and its item table, and the check registry.

Rule (tests/test_layering.py): ``audit.core`` imports nothing from the rest of ``audit``
nor from ``model``, ``sim`` or ``reports``; those three import from ``audit.core`` only.
"""
