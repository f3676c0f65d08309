"""Evaluation: offline metrics of a flight (the paper's AE, FTV, tau_as, d_max, ...) and its plots.

Used by the simulators, the benches and `svt-companion log-report`; the flying service needs none of it. The plots
need matplotlib, an optional extra (`pip install 'svt-companion[plot]'`).
"""
