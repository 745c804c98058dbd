"""Pure numpy geometry: transforms, the camera model, labels, surfaces, sampling, noise, textures and the maths of registration."""
