"""A platform of pneumatic struts under one rigid payload (issue 26): its geometry and kinematics
(:mod:`~rtctl.platform.geometry`), the layouts that give its joints
(:mod:`~rtctl.platform.layout`), the platform of a rig config with its static load, work
points and modes (:mod:`~rtctl.platform.model`), ``rtctl platform``
(:mod:`~rtctl.platform.report`) and its picture of the geometry (:mod:`~rtctl.platform.picture`)."""

from rtctl.platform.model import Failed, Platform, failer, load_platform, platform_of

__all__ = ["Failed", "Platform", "failer", "load_platform", "platform_of"]
