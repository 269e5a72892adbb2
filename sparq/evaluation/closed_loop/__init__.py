"""Closed-loop simulation with perception failures (``python simulate.py``, docs/closed_loop.md)."""
