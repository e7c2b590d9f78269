"""Benchmarks: rti_mpc's per-step time, and the peers a user would pick instead.

A development-only package of the source checkout (``bench/rti_bench``), not
installed with rti_mpc. ``step_time`` needs only rti_mpc;
``compare`` runs the peers (SciPy SLSQP always; CasADi and cvxpy from the
``bench`` extra, skipped with a note when missing). Run them as
``rti-mpc bench`` or ``python bench/step_time.py`` / ``python bench/compare.py``.
"""
