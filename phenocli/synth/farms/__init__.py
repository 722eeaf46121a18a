"""Drawn farms (``pheno synth --vary``): ``build`` makes the scene of a ``variety.FarmSpec``,
``truth`` its hazard grid, features and airborne view. The space itself is ``synth/variety.py``."""
