"""Metrics and their plots: ``localization`` (paper Table 1), ``navigation``; plots in
``plots``. Metrics are computed here only (DESIGN.md convention 14)."""
