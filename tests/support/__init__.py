"""Fixtures of the test suite, one module per kind of thing a test needs.

- :mod:`support.bus`: a real in-process Zenoh router on a free loopback port, clients of it, a wait for a
  subscription to be reachable, and the liveliness tokens of ready services.
- :mod:`support.services`: a service run in a thread of the test process, or as its own process.
- :mod:`support.camera`: the ZED 2 camera and exact observations of a world point through a camera pose.
- :mod:`support.robot`: robot states of a camera pose.
- :mod:`support.waiting`: polling for a condition (and for its holding throughout a while).
- :mod:`support.shared`: the models and media in ../shared.
- :mod:`support.echo_service`: a minimal service on the skeleton, run as a script.
"""
