"""Where ``ugvlearn`` caches evaluation results: the user's cache directory of the platform.

The fixed settings and the rules do not depend on the policy, so ``ugvlearn evaluate``,
``train`` (its final evaluation), ``sweep`` and ``demo`` keep their results (one small JSON
file per method, map set and env: ``evaluate.cache_key``) in :func:`cache_dir` and drive them
only once. The cache can be deleted at any time: what is missing is driven again.
"""

from __future__ import annotations

import os
import sys

ENV_VAR = "UGVLEARN_CACHE"
"""The environment variable that, when set, names the cache directory."""


def cache_dir(platform: str = sys.platform) -> str:
    """The evaluation cache directory (not created here: the first result stored creates it).

    In this order:

    * ``$UGVLEARN_CACHE``, when set and not empty;
    * on Windows ``%LOCALAPPDATA%\\ugvlearn\\Cache``;
    * on macOS ``~/Library/Caches/ugvlearn``;
    * elsewhere (Linux) ``$XDG_CACHE_HOME/ugvlearn``, else ``~/.cache/ugvlearn`` (the XDG
      base directory specification: a relative ``XDG_CACHE_HOME`` is ignored).

    ``platform`` is ``sys.platform``'s value ('linux', 'darwin', 'win32').
    """
    chosen = os.environ.get(ENV_VAR)
    if chosen:
        return os.path.abspath(os.path.expanduser(chosen))
    home = os.path.expanduser("~")
    if platform == "win32":
        local = os.environ.get("LOCALAPPDATA") or os.path.join(home, "AppData", "Local")
        return os.path.join(local, "ugvlearn", "Cache")
    if platform == "darwin":
        return os.path.join(home, "Library", "Caches", "ugvlearn")
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = xdg if os.path.isabs(xdg) else os.path.join(home, ".cache")
    return os.path.join(base, "ugvlearn")


def describe() -> str:
    """One sentence for a command's ``--help``: where the cache is, and that it may go."""
    return (f"evaluation cache: {cache_dir()} (${ENV_VAR} sets another): the fixed settings' "
            "and rules' results, which do not depend on the policy; delete it at any time "
            "(what is missing is driven again)")
