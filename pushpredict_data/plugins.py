"""Predictors that live outside pushpredict_core (which must not import pybullet).

``physics`` (:mod:`rig_sim.predictor`) and the hybrids ``HYBRID-*`` (:mod:`rig_sim.hybrid`) run on PyBullet; the command
line tool, the experiment runner and the ROS nodes call :func:`load_plugins`
so that it joins the registry next to the core predictors.
"""

from __future__ import annotations

from pushpredict_core.predictors.base import add_plugin_module

PLUGINS = ("rig_sim.predictor", "rig_sim.hybrid")


def load_plugins() -> None:
    """Register the plug-in predictors (idempotent)."""
    for mod in PLUGINS:
        add_plugin_module(mod)
