"""The autopilot side: driving a real rover (PX4 or ArduPilot) over MAVLink, and simulated
rovers that speak the same MAVLink.

Not on the reading path of the learning system; read it after the env (tutorial 07). Three
sub-packages and two modules, each importing only the ones before it and the world below it:

* ``mapfile``: the map file that ``drive --map`` reads and ``simrover --save-map`` writes.
* ``mavlink``: the MAVLink client (``client.RoverClient``) with its vocabulary
  (``protocol``), setpoints, watchdog and stop sequence, link and parameters. It knows
  nothing of the world, the planner or learning.
* ``drive``: the deploy loop of ``ugvlearn drive`` (``loop``): telemetry -> known map
  (``known_maps``) -> the trained policy (``policy``) -> planner -> setpoints, and the signals
  that stop it (``signals``). It knows the env and the planner, nothing of training.
* ``simrover``: ``ugvlearn simrover``, a rover of ``ugvlearn.world`` behind MAVLink
  (``vehicle``), PX4-flavoured or with ArduPilot's GUIDED mode (``ugvlearn.guided``), its
  setpoint rules (``targets``) and test maps (``maps``).
* ``sim_to_real``: the paper's courses of §V-C driven on a vehicle and in the env, and
  Fig. 9-11 from their records.
"""
