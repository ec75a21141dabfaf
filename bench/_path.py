"""Imported first by each benchmark: `bench/hil.py` is named like the package it measures, so a
script's own folder must not shadow the installed `hil` package. Also pins numeric libraries to
one core, before numpy loads."""

import os
import sys

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
