"""Lazy package exports (PEP 562), shared by the dimwam, pipeline and stages packages: `package.Name` imports
its module on first use, so importing a package (or a torch-free module such as dimwam.observation) imports
neither torch nor the simulator."""
import importlib


def lazy_exports(package: str, exports: dict[str, str]):
    """A module `__getattr__` for `package` that resolves each name of `exports` (name -> module) on first use."""
    def __getattr__(name):
        if name in exports:
            return getattr(importlib.import_module(exports[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
