"""Fixtures of the test suite, one module per kind of thing a test needs.

- :mod:`support.bus`: a real in-process Zenoh router on a free loopback port, clients of it, a wait for a
  subscription to be reachable, and the liveliness tokens of ready services.
- :mod:`support.services`: a service run in a thread of the test process, or as its own process.
- :mod:`support.camera`: the ZED 2 camera and exact observations of a world point through a camera pose.
- :mod:`support.robot`: robot states of a camera pose.
- :mod:`support.waiting`: polling for a condition (and for its holding throughout a while).
- :mod:`support.shared`: the models and media in ../shared.
- :mod:`support.echo_service`: a minimal service on the skeleton, run as a script.
- :mod:`support.session`: a synthetic session's repetition logs and messages (figures, the live view).
- :mod:`support.models`: trained model records of a synthetic skill (the model store).
- :mod:`support.calibration`, :mod:`support.launch`, :mod:`support.robot_bridge`, :mod:`support.viewpoint`,
  :mod:`support.viz`: what a component's tests in two tiers share (its rig, fixtures, helpers).
- :mod:`support.node_clients`: the official TypeScript Foxglove clients of tests/node, run through node.
- :mod:`support.foxglove_decode`: Foxglove messages decoded as Foxglove reads them.

The fakes of the hardware SDKs are in tests/fakes; the tiers are tests/unit, tests/integration, tests/system.
"""
