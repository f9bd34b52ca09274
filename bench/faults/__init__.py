"""``laif bench faults``: the two-machine lab deployment under faults and hostile input.

The lab of ``deploy/lab.toml`` runs on two hosts made of Linux network
namespaces joined through a third one, the lab switch (the "lab link"), with
the lab machines' kernel settings (``deploy/lab/sysctl/``): the robot PC
(router, robot bridge, fusion, viewpoint: each host's ``laif launch``) and the
GPU box (perception), with the real security configuration (mutual TLS on the lab
link, user/password per identity, the router's access control) rendered by
``laif certs`` into a temporary folder, and the simulated robot and camera in
place of the hardware. The measuring side (the "operator") is this process,
in the initial namespace, reaching the robot PC over a second veth pair (a
management link) with the operator identity.

Scenarios, in order, each reporting its figures (``run`` returns them all):

``pipeline``        a repetition across the link: observations fused, model trained, clock offset measured
``link_cut``        the lab switch drops every frame for 3.5 s while the robot follows twists: time until the
                    robot is at rest, what the stack reports, until perception's liveliness is gone (target 3 s),
                    and the link restored: data back (target 3 s) and no service was restarted
``fusion_kill``     SIGKILL of fusion during a repetition, restarted by its launcher: the stored
                    repetitions intact, the running one reported aborted
``router_restart``  SIGKILL of the router process, restarted by its launcher: time until every service is
                    back (liveliness and data)
``access_control``  twists from clients without credentials, without a certificate, or with the perception
                    identity: none delivered, the robot does not move (and a positive control with the
                    viewpoint identity that does move it)
``fuzz``            >= 10000 malformed and hostile messages to every service's keys: crashes, rejected,
                    reached_robot

Every scenario's object carries ``crashes``, ``rejected`` and ``reached_robot``.
Without ``ip netns`` (not root, no iproute2) the same lab runs on loopback
("loopback" mode: everything but ``link_cut``, which is reported skipped with
the reason). The namespaces and veths are removed on every exit path.

The modules: :mod:`~laif.bench.faults.namespaces` (the two hosts),
:mod:`~laif.bench.faults.lab` (the lab's configuration, launchers and operator),
:mod:`~laif.bench.faults.scenarios`, the hostile clients that run on a host
(:mod:`~laif.bench.faults.attacks`, :mod:`~laif.bench.faults.fuzz`, started
through ``python -m laif.bench.faults``) and :mod:`~laif.bench.faults.report`
(``run``, what ``laif bench faults`` prints).
"""
