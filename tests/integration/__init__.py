"""Integration tier: parts working together in the test process.

A service (run in a thread, as its command would run it) against a real in-process Zenoh router on loopback
(``support.bus``), and the offline studies end to end (the simulation's claims, the benches' claims, the real
perception models on the real media). No process of its own: those are tests/system's. Mirrors the source tree:
``integration/services/fusion/test_service.py`` tests ``services/fusion/service.py``.
"""
