"""Packages whose public names are loaded on first use, so that ``import mcrl`` and the CLI start fast.

A package lists its public names and the module each comes from; :func:`lazy_exports` gives it the module-level
``__getattr__`` and ``__dir__`` (PEP 562) that import a name's module when the name is first asked for.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` of ``package``, whose public names are ``exports`` (name -> the absolute
    name of the module, or subpackage, that defines or exports it)."""

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(exports[name]), name)
        setattr(sys.modules[package], name, value)  # later look-ups find a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(exports)

    return sorted(exports), __getattr__, __dir__


def defining_modules(public: dict[str, str]) -> dict[str, str]:
    """name -> the module that defines it, from ``public``: name -> a module, or a package whose ``_EXPORTS`` names
    the module (only packages are imported, and they are light: a docstring and their ``_EXPORTS``)."""
    modules = {}
    for name, where in public.items():
        if importlib.util.find_spec(where).submodule_search_locations is None:
            modules[name] = where
        else:
            modules[name] = importlib.import_module(where)._EXPORTS[name]
    return modules


def exports_by_module(package: str, modules: dict[str, tuple[str, ...]]) -> dict[str, str]:
    """name -> module from ``modules``: a private module of ``package`` (``"_tabular"``), or a module of another
    package by its absolute name (``"mcrl.logs._quarantine"``) -> the names it exports."""
    return {name: module if module.startswith("mcrl.") else f"{package}.{module}"
            for module, names in modules.items() for name in names}
