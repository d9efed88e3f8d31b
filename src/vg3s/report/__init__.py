"""Sweep reports: collect a multirun directory and lay it out like the paper's tables.

``python -m vg3s report SWEEP_DIR`` (also run at the end of every multirun by
:class:`vg3s.report.callback.ReportCallback`) writes ``table.md``, ``table.csv`` and ``table.png``.
"""
