"""The library's version, in a module of its own: the modules that record it (checkpoints, datasets) import it
from here, not from the package, whose ``__init__`` imports them in turn (``tests/test_imports.py``)."""

__version__ = "0.1.0"
