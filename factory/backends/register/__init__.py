"""Multi-view pose estimation with open3d: object clouds from boxes and depth, registration methods, cross-view consensus, projection of poses into views."""
