"""A simulated Franka Panda that rearranges a scene (pick and place) and moves the hand camera:
robot (kinematics and joint control), planning (grasps, slots, views), reconfigure (the whole move)."""
