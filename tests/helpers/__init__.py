"""Helpers shared by the tests (importable as ``helpers.<module>``: ``tests/`` is on
``sys.path``). The session fixtures built on them (``synthetic_root``, ``tiny_overrides``,
``trained_run``) are in ``tests/conftest.py``."""
