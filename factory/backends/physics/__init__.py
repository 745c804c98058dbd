"""Physics with pybullet: bodies of prepared models and surfaces, dropping and settling piles, the arm that rearranges them."""
