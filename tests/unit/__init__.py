"""Unit tier: one piece in isolation, in the test process; no process started, no Zenoh session (so no router).

The maths (common/), the messages and settings, the services' pure parts (the safety functions, the robot loop
on a fake or simulated arm, perception's pipeline, the model store), the tools' pure parts. The rule is enforced
(``conftest.py``). Mirrors the source tree: ``unit/common/test_dmp.py`` tests ``common/dmp.py``. The inner loop:
``./run test tests/unit``.
"""
