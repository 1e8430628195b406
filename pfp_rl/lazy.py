"""Public names of a package imported on first use (PEP 562), so importing the package stays light.

Examples:
    >>> import sys, types
    >>> package = types.ModuleType("demo_package")
    >>> sys.modules["demo_package"] = package
    >>> package.__getattr__, package.__dir__ = lazy_exports("demo_package", {"sqrt": "math", "json": "json"},
    ...                                                     modules=("json",))
    >>> package.sqrt(4.0), package.json.__name__
    (2.0, 'json')
"""
from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Collection, Mapping
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, str], *, modules: Collection[str] = ()
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package``, whose public names ``exports`` maps to the module
    defining each; a name in ``modules`` is that module itself. A name is imported when first used, then
    kept in the package; an unknown name raises an AttributeError listing the public ones.
    """
    public = sorted(exports)

    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}; public names: {public}")
        module = importlib.import_module(exports[name])
        value = module if name in modules else getattr(module, name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(public))

    return __getattr__, __dir__


__all__ = ["lazy_exports"]
