"""Benchmarks of the package (``diffdesign bench ...``); see :mod:`.sim`."""
