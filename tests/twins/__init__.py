"""Test-only twins: plain-Python reference implementations that the tests compare mcrl's kernels with."""
