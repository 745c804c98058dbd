"""Rendering with pybullet: EGL or TinyRenderer views with exact labels, pasted uniform scenes, and the reality gap."""

from factory.backends.native import quiet_native

with quiet_native():  # pybullet prints its build time when first imported
    import pybullet  # noqa: F401
