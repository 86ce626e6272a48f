"""Plain NumPy / itertools reference implementations the tests compare against.

The benchmarks import them from here too (``from tests.reference.memory import ...``).
"""
