"""Lazy module attributes (PEP 562): a package names what it offers, and imports the
module behind a name only when someone uses it (so importing the package stays cheap)."""
from __future__ import annotations

from importlib import import_module


def lazy_attributes(package: str, table: dict[str, str]):
    """``(__getattr__, __dir__)`` for ``package`` serving ``table`` (name → module path)."""

    def __getattr__(name):
        if name in table:
            return getattr(import_module(table[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        import sys

        return sorted(list(vars(sys.modules[package])) + list(table))

    return __getattr__, __dir__
