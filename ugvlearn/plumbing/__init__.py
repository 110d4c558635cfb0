"""The plumbing: what the modules on the reading path use but a student need not read.

* ``atomic``: the one atomic file write, and ``.npz`` files of arrays;
* ``arrays``: the shape checks of a loss's arrays (``ugvlearn.sac``);
* ``checkpoint``: the SAC agent's checkpoint file format;
* ``configs``: nested config dataclasses from a run's ``config.json``;
* ``overrides``: ``--set key=value`` on nested configs;
* ``runlog``: a run's CSV logs;
* ``progress``: a progress bar that can be switched off;
* ``tables``: Markdown pipe tables, aligned for a terminal;
* ``cachedir``: where evaluation results are cached (the user's cache directory);
* ``gym_compat``: Gymnasium's ``Env`` and ``Box``, or stand-ins without it;
* ``raycluster``: Ray, the optional engine of ``ugvlearn sweep``;
* ``notebooks``: the tutorials as Jupyter notebooks (``ugvlearn notebooks``).

Nothing here imports the rest of the package (import-linter, ``setup.cfg``).
"""
