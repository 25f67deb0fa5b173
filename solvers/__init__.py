"""Verification backends behind one small interface (installed as ``fpl_verify.solvers``)."""
