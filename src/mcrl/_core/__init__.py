"""mcrl's bottom layer: what every other part uses and that depends on nothing of mcrl.

Errors, JSON conversion, random streams, finite spaces, argument checks, statistics, threads, atomic files and the
executors (local and Ray). Private: the public names are re-exported by :mod:`mcrl`.
"""
