"""Import open3d without its web and plotly viewers, which matmap never uses.

open3d 0.20's `open3d.visualization` imports its plotly/dash viewer (draw_plotly) at import
time, and its wheel requires dash, plotly, flask, werkzeug, nbformat and ipywidgets for it.
The runtime image leaves those out (deploy/lock_runtime.py: OPEN3D_VIEWER_DEPS): when they are
not installed, `load()` registers a stand-in for `open3d.visualization.draw_plotly` whose
functions raise ImportError, then imports open3d. Where they are installed (a dev venv) open3d
imports as usual. Every runtime module gets open3d from here.
"""
from __future__ import annotations

import importlib.util
import sys
import types

VIEWER_MODULE = "open3d.visualization.draw_plotly"


def _viewer_stand_in() -> types.ModuleType:
    module = types.ModuleType(VIEWER_MODULE)
    module.__doc__ = "stand-in: open3d's plotly viewer is not part of the matmap runtime"

    def missing(*_args, **_kwargs):
        raise ImportError("open3d's plotly/dash viewer is not installed in the matmap runtime "
                          "(pip install plotly dash to use it)")

    module.get_plotly_fig = module.draw_plotly = module.draw_plotly_server = missing
    return module


def _viewer_installed() -> bool:
    try:
        return all(importlib.util.find_spec(name) is not None for name in ("plotly", "dash"))
    except (ImportError, ValueError):  # a finder that refuses them: not usable either
        return False


def load() -> types.ModuleType:
    """The open3d module (imported once); works with or without its viewer dependencies."""
    if "open3d" not in sys.modules and not _viewer_installed():
        sys.modules.setdefault(VIEWER_MODULE, _viewer_stand_in())
    import open3d
    return open3d
