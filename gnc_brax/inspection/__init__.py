"""``train.py --eval RUN_DIR``: see what a run learned (returns, an MP4, an offline HTML viewer).

``run`` opens the run folder and restores its policy, ``episodes`` plays it, ``scene`` frames
what it looks like, ``render`` writes the MP4, ``meshes`` and ``viewer`` the page (its HTML and JS
in ``viewer.html``), ``cli`` is the command.
"""
from gnc_brax.inspection.cli import main

__all__ = ["main"]
