"""SPARQ: safety evaluation for perception and recovery Q-network.

Stages, in the order data flows (a module imports only from its own stage and those before it):
``scene`` -> ``scenes`` (sources) -> ``planning`` -> ``failures`` -> ``viz`` -> ``dataset``
-> ``models`` -> ``monitor`` -> ``evaluation``. ``viz`` draws scenes, plans, labels and failures,
so it needs the stages before it, and the dataset report and training plots draw with it.
``sparq.config`` sits below every stage. ``tests/test_layers.py`` checks the order.
"""

__version__ = "0.1.0"
