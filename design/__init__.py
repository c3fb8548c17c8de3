"""quadfdi design pipeline: vehicle model -> LPV vertices -> LMI syntheses -> certificate -> gains.

Importing :mod:`design` (and :mod:`design.conventions`, :mod:`design.vehicle`,
:mod:`design.lpv`, :mod:`design.measurements`, :mod:`design.gains`) never imports cvxpy:
the companion uses these at run time.  Only :mod:`design.synthesis` needs the solver.
"""

__all__ = ["conventions", "vehicle", "lpv", "measurements", "gains", "errors"]
