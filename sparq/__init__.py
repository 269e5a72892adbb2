"""SPARQ: safety evaluation for perception and recovery Q-network.

Stages, in the order data flows (a module imports only from stages before it):
``scene`` -> ``scenes`` (sources) -> ``planning`` -> ``failures`` -> ``dataset`` -> ``models``
-> ``evaluation`` -> ``monitor``. ``viz`` draws any of them and is imported by none.
"""

__version__ = "0.1.0"
