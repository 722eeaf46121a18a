"""Measuring outputs against ground truth (``pheno eval``)."""
