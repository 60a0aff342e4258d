"""Proof: the thesis' baselines, evaluation against ground truth and reports.

``baselines`` (the power fit and the classical estimates),
``evaluate`` (a model against labelled frames), ``evaluate_tables`` (captured area tables),
``metrics`` (the one relative-error summary), ``report`` (tables and plots).
"""
