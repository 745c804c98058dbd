"""Rendering with pybullet: EGL or TinyRenderer views with exact labels, pasted uniform scenes, and the reality gap."""
