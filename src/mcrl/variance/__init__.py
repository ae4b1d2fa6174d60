"""Variance reduction for Monte Carlo prediction and policy comparison, each with its measured reduction factor.

See docs/variance-reduction.md. Public functions are exported from :mod:`mcrl`.
"""
