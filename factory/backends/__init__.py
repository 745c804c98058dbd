"""The engines the handlers drive: physics (pybullet), render (EGL, TinyRenderer), detector (torchvision), register (open3d)."""
