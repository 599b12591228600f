"""Each robot its own process: the World and the robots' controllers as Zenoh nodes.

* :mod:`~formula_mpc.nodes.encoding`: the versioned binary messages (no pickle);
* :mod:`~formula_mpc.nodes.keys`: the key expressions, per run, robot and topic;
* :mod:`~formula_mpc.nodes.transport`: Zenoh sessions and the robots' mailboxes (a
  :class:`~formula_mpc.bus.MessageBus` fed by subscribers);
* :mod:`~formula_mpc.nodes.robot_node`: ``formula robot``, one robot's controller;
* :mod:`~formula_mpc.nodes.world_node`: ``formula world``, the World in lockstep or real time;
* :mod:`~formula_mpc.nodes.launcher`: ``formula deploy``, the world and one process per robot.

``import formula_mpc`` does not import Zenoh; :mod:`~formula_mpc.nodes.encoding` and
:mod:`~formula_mpc.nodes.keys` need only numpy, the node modules import ``zenoh`` (extra
``zenoh``) when they open a session (docs/zenoh.md).
"""
