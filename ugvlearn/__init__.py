"""ugvlearn: learned real-time control of a rover planner's v_max and a_max, from scratch.

Modules (data flows one way): ``nn`` -> ``nn_fast`` -> ``nets`` (+ ``optim``) -> ``sac``;
``grid`` -> ``bspline`` -> ``planner``; ``grid`` -> ``world``; ``world`` + ``planner`` ->
``env``; ``env`` + ``sac`` -> ``train`` / ``evaluate``; ``mavlink`` (knows nothing of the
world) and ``simrover`` (backed by ``world``). README.md's module map says what to read first.
"""

__version__ = "0.1.0"
