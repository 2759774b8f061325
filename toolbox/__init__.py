"""Numeric toolbox: generated CasADi functions, closed-loop simulation, metrics,
figures and reports.  Importing it is cheap: no SymPy, matplotlib or
python-control at import time."""
