"""Comparing runs: MLflow runs side by side (:mod:`~clothreg.compare.runs`), and two
result trees file by file (:mod:`~clothreg.compare.outputs`); ``clothreg compare``."""
