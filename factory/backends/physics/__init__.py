"""Physics with pybullet: bodies of prepared models and surfaces, dropping and settling piles, the arm that rearranges them."""

from factory.backends.native import quiet_native

with quiet_native():  # pybullet prints its build time when first imported
    import pybullet  # noqa: F401
