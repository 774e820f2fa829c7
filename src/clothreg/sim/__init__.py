"""The embedded default dataset: garments sewn from patterns, simulated with MuJoCo.

Public API: :func:`clothreg.sim.simulate.simulate` (one garment, all subjects and clips;
returns arrays) and :func:`clothreg.sim.simulate.write_simulation` (the dataset folder),
:func:`clothreg.sim.quality.write_quality` (the quality report). See docs/simulate.md.
"""
