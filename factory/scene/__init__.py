"""The scene model: what a run makes (spec), how it is read from TOML (load), built-in objects, camera rigs, meshes and their files, settled scenes and views."""
